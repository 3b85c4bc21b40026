"""What the odometry drift's per-metre terms see on the physics plant: sway or travel.

Run: ``python bench/odometry_sway.py [--hold-s 14] [--episodes N]``. The drift model
(:class:`~traj_vln_mj.control.odometry.OdometryDrift`) charges its per-metre yaw and position
noise on the pelvis's 2D displacement between updates (every control period, 0.1 s), so any
pelvis oscillation counts as "metres walked". This measures how much, with the shipped
``[odometry]`` profile, and prints ``name: value`` lines:

- a zero-command hold of ``--hold-s`` s after a 45 deg turn in place on plain_0's start:
  ``hold_sway_path_m`` (sum of per-update pelvis displacements), ``hold_net_travel_m``
  (|end - start|), ``hold_yaw_sigma_deg`` (the 1-sigma odometry yaw drift the model gives over the
  hold) and ``hold_yaw_sigma_gyro_deg`` (its per-second part alone);
- the teacher over the first ``--episodes`` shipped episodes (default all; 0 skips), per turn
  (a call the follower executed as a turn): ``turn_path_m_mean`` (per-update path),
  ``turn_path_gait_window_m_mean`` (sum of net displacements over windows of one gait cycle,
  1.0 s: the path with the in-cycle sway removed), ``turn_net_travel_m_mean``,
  ``turn_yaw_sigma_deg_mean`` (the model's 1-sigma yaw drift over the turn),
  ``turn_yaw_sigma_gait_window_deg_mean`` (the same if per-metre terms used the gait-window
  path), ``turn_per_m_variance_share`` (the per-metre part of the yaw variance), and for the
  turn with the largest drift: ``worst_drift_deg``, ``worst_drift_z`` (drift / sigma),
  ``worst_drift_path_m``, ``worst_drift_net_m``; ``drift_z_rms`` over all turns (about 1 if the
  drifts are the model's own draws); one ``turn EPISODE CMD: ...`` line per turn.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from timing_suite import odometry_yaw_drift, shipped_episodes  # noqa: E402

import traj_vln_mj  # noqa: E402,F401  (headless GL backend first)
from traj_vln_mj.control.follower import Twist  # noqa: E402
from traj_vln_mj.control.odometry import OdometryDrift, OdometryDriftConfig  # noqa: E402
from traj_vln_mj.control.physics import PhysicsPlant  # noqa: E402
from traj_vln_mj.control.response import shipped_odometry_drift  # noqa: E402
from traj_vln_mj.episode import EpisodeConfig, run_episode  # noqa: E402
from traj_vln_mj.planners import make_planner  # noqa: E402
from traj_vln_mj.scene import load_scene  # noqa: E402
from traj_vln_mj.world import build_world  # noqa: E402

#: One gait cycle of the shipped policy (s; ``LocomotionPolicyConfig.gait_period``).
GAIT_WINDOW_S = 1.0


class RecordingDrift(OdometryDrift):
    """The drift model, logging (time, true pose) at every update."""

    def __init__(self, config: OdometryDriftConfig) -> None:
        super().__init__(config)
        self.log: list[list[float]] = []
        self._t = 0.0

    def reset(self, true_pose2d: np.ndarray) -> np.ndarray:
        self.log, self._t = [], 0.0
        self.log.append([0.0, *(float(v) for v in true_pose2d)])
        return super().reset(true_pose2d)

    def update(self, true_pose2d: np.ndarray, dt: float) -> np.ndarray:
        self._t += dt
        self.log.append([self._t, *(float(v) for v in true_pose2d)])
        return super().update(true_pose2d, dt)


def path_m(xy: np.ndarray) -> float:
    """Summed length (m) of the displacements between consecutive rows of ``xy`` (N, 2)."""
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0


def yaw_sigma_deg(cfg: OdometryDriftConfig, metres: float, seconds: float) -> float:
    """The model's 1-sigma yaw drift (deg) over ``metres`` walked in ``seconds``."""
    return math.degrees(math.sqrt(cfg.yaw_rw_per_m**2 * metres + cfg.yaw_rw_per_s**2 * seconds))


def segment(log: np.ndarray, t0: float, t1: float, dt: float) -> dict[str, float]:
    """Path figures of the logged true poses (rows t, x, y, yaw) from ``t0`` to ``t1``."""
    rows = log[(log[:, 0] >= t0 - 1e-9) & (log[:, 0] <= t1 + 1e-9)]
    every = max(1, round(GAIT_WINDOW_S / dt))
    cfg = shipped_odometry_drift()
    seconds = t1 - t0
    path, windowed = path_m(rows[:, 1:3]), path_m(rows[::every, 1:3])
    per_m = cfg.yaw_rw_per_m**2 * path
    return {
        "path_m": path,
        "path_gait_window_m": windowed,
        "net_travel_m": float(np.linalg.norm(rows[-1, 1:3] - rows[0, 1:3])),
        "yaw_sigma_deg": yaw_sigma_deg(cfg, path, seconds),
        "yaw_sigma_gait_window_deg": yaw_sigma_deg(cfg, windowed, seconds),
        "yaw_sigma_gyro_deg": yaw_sigma_deg(cfg, 0.0, seconds),
        "per_m_variance_share": per_m / (per_m + cfg.yaw_rw_per_s**2 * seconds),
    }


def hold(hold_s: float, dt: float) -> dict[str, float]:
    """A zero-command hold after a 45 deg turn in place on plain_0's start."""
    scene = load_scene("plain_room")
    world = build_world(scene, plant="physics")
    try:
        plant = world.plant
        if not isinstance(plant, PhysicsPlant):
            raise TypeError(f"build_world gave a {type(plant).__name__}, not a PhysicsPlant")
        plant.drift = drift = RecordingDrift(plant.config.odometry)
        episode = {e.episode_id: e for e in scene.episodes}["plain_0"]
        plant.reset(np.array([*episode.start[:2], episode.start_yaw]))
        for _ in range(round(math.radians(45) / 0.5 / dt)):
            plant.apply(Twist(wz=0.5), dt)
        t0 = plant.time
        for _ in range(round(hold_s / dt)):
            plant.apply(Twist(), dt)
        fig = segment(np.array(drift.log), t0, plant.time, dt)
    finally:
        world.close()
    return {
        "hold_sway_path_m": fig["path_m"],
        "hold_net_travel_m": fig["net_travel_m"],
        "hold_yaw_sigma_deg": fig["yaw_sigma_deg"],
        "hold_yaw_sigma_gyro_deg": fig["yaw_sigma_gyro_deg"],
    }


def turns(limit: int | None) -> list[dict[str, float | str]]:
    """Per-turn path figures of the teacher over the first ``limit`` shipped episodes."""
    out: list[dict[str, float | str]] = []
    for scene, ep in shipped_episodes(limit):
        world = build_world(scene.for_start(episode=ep), plant="physics")
        try:
            plant = world.plant
            if not isinstance(plant, PhysicsPlant):
                raise TypeError(f"build_world gave a {type(plant).__name__}, not a PhysicsPlant")
            plant.drift = drift = RecordingDrift(plant.config.odometry)
            result = run_episode(
                world.episode_io(), make_planner("teacher"), EpisodeConfig(), episode=ep
            )
        finally:
            world.close()
        log = np.array(drift.log)
        dt = float(np.median(np.diff(log[:, 0])))
        for call in result.calls:
            t0, t1 = call.execution_start_s, call.execution_end_s
            if call.turn is None or t0 is None or t1 is None:
                continue
            fig: dict[str, float | str] = {"episode": ep.episode_id}
            fig.update(segment(log, t0, t1, dt))
            fig["commanded_deg"] = float(call.turn["commanded_deg"])
            fig["error_deg"] = float(call.turn["error_deg"])
            fig["drift_deg"] = odometry_yaw_drift(result, t0, t1)
            fig["seconds"] = t1 - t0
            out.append(fig)
    return out


def summary(rows: list[dict[str, float | str]]) -> dict[str, float]:
    """The per-turn means and the worst drift's figures of the module doc."""

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) for r in rows])

    z = col("drift_deg") / col("yaw_sigma_deg")
    worst = int(np.argmax(col("drift_deg")))
    out = {"turns": float(len(rows))}
    for name in ("path_m", "path_gait_window_m", "net_travel_m", "yaw_sigma_deg"):
        out[f"turn_{name}_mean"] = float(col(name).mean())
    out["turn_yaw_sigma_gait_window_deg_mean"] = float(col("yaw_sigma_gait_window_deg").mean())
    out["turn_per_m_variance_share"] = float(col("per_m_variance_share").mean())
    out["drift_z_rms"] = float(np.sqrt(np.mean(z**2)))
    out["worst_drift_deg"] = float(col("drift_deg")[worst])
    out["worst_drift_z"] = float(z[worst])
    out["worst_drift_path_m"] = float(col("path_m")[worst])
    out["worst_drift_net_m"] = float(col("net_travel_m")[worst])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hold-s", type=float, default=14.0, help="seconds of holding")
    parser.add_argument("--dt", type=float, default=0.1, help="hold: odometry update period (s)")
    parser.add_argument("--episodes", type=int, default=None, help="first N shipped episodes")
    args = parser.parse_args(argv)
    for name, value in hold(args.hold_s, args.dt).items():
        print(f"{name}: {value:.4f}")
    if args.episodes == 0:
        return 0
    rows = turns(args.episodes)
    for r in rows:
        keys = ["error_deg", "drift_deg", "seconds", "path_m", "path_gait_window_m"]
        keys += ["net_travel_m", "yaw_sigma_deg"]
        text = " ".join(f"{k}={float(r[k]):.3f}" for k in keys)
        print(f"turn {r['episode']} {float(r['commanded_deg']):+.0f}: {text}")
    if rows:
        for name, value in summary(rows).items():
            print(f"{name}: {value:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
