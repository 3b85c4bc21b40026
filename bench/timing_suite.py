"""The timing suite: the teacher over every shipped episode under realistic timing.

Run: ``python bench/timing_suite.py [--episodes N] [--only NAME ...]``. Configurations:

- ``response_sync``: ``--plant response --planner-latency 1.0 --planning sync``;
- ``response_async``: ``--plant response --planner-latency 1.0 --planning async``;
- ``physics``: ``--plant physics`` (the G1 walking on its policy; needs the physics extra).

For each it prints ``name: value`` lines: episodes, SR, falls, NE, nDTW, collisions and
simulated seconds per episode, the largest turn error and its share within max(2 deg, 5 %) of
the commanded angle, the mean simulated seconds from a turn's start until the follower judged
it settled (``turn_s_mean``), the largest drift of the odometry yaw against the true yaw over
one turn (``turn_odometry_drift_deg_max``: part of every turn error, which the follower, closing
the loop on odometry, cannot see), the mean and max ``waypoint_error_m``, and whether the
targets hold (``CONFIG_targets_met: 1``; response SR >= 0.9, physics SR >= 0.8 with 0 falls,
every turn within max(2 deg, 5 %), ``waypoint_error_m`` mean <= 0.03 m).
``--episodes N`` takes the first N episodes of the shipped scenes (in order), for CI.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import traj_vln_mj  # noqa: E402,F401  (headless GL backend first)
from traj_vln_mj.control.physics import PhysicsPlantConfig  # noqa: E402
from traj_vln_mj.control.plant import PlantConfig  # noqa: E402
from traj_vln_mj.episode import EpisodeConfig, EpisodeResult, run_episode  # noqa: E402
from traj_vln_mj.planners import make_planner  # noqa: E402
from traj_vln_mj.scene import list_scenes, load_scene  # noqa: E402
from traj_vln_mj.scene.episodes import Episode  # noqa: E402
from traj_vln_mj.scene.loader import Scene  # noqa: E402
from traj_vln_mj.world import build_world  # noqa: E402

#: name -> (plant, EpisodeConfig settings, minimum SR).
CONFIGS: dict[str, tuple[str, dict[str, Any], float]] = {
    "response_sync": ("response", {"planner_latency": "1.0", "planning": "sync"}, 0.9),
    "response_async": ("response", {"planner_latency": "1.0", "planning": "async"}, 0.9),
    "physics": ("physics", {}, 0.8),
}
WAYPOINT_ERROR_TARGET_M = 0.03


def shipped_episodes(limit: int | None) -> list[tuple[Scene, Episode]]:
    """(scene, episode) of every shipped scene's episodes, in order; the first ``limit``."""
    out: list[tuple[Scene, Episode]] = []
    for name in list_scenes():
        scene = load_scene(name)
        out += [(scene, ep) for ep in scene.episodes]
    return out[:limit] if limit is not None else out


def odometry_yaw_drift(result: EpisodeResult, t0: float, t1: float) -> float:
    """|odometry yaw change - true yaw change| (deg) from ``t0`` to ``t1`` (simulated s) of an
    episode result: how far the robot's own heading estimate drifted over a turn."""
    if result.odometry is None:
        return 0.0
    change = []
    for log in (result.odometry, result.poses):
        rows = np.asarray(log, dtype=np.float64)
        yaw = np.unwrap(rows[:, 3])
        change.append(np.interp(t1, rows[:, 0], yaw) - np.interp(t0, rows[:, 0], yaw))
    return float(np.degrees(abs(change[0] - change[1])))


def run_config(
    name: str,
    episodes: list[tuple[Scene, Episode]],
    *,
    plant_config: PlantConfig | PhysicsPlantConfig | None = None,
    turn_errors: list[tuple[float, float]] | None = None,
) -> dict[str, float]:
    """Run one configuration over ``episodes``; its figures. ``plant_config``: the plant's
    settings (default the shipped ones); ``turn_errors``: gets each turn's (error, commanded)
    in degrees appended."""
    plant, settings, min_sr = CONFIGS[name]
    sr, falls, turn_ok, turn_max, wp_means, wp_max = [], 0, [], 0.0, [], 0.0
    turn_s: list[float] = []
    turn_drift = 0.0
    ne, ndtw, collisions, sim_s = [], [], [], 0.0
    t0 = time.perf_counter()
    worlds: dict[tuple[str, int], tuple] = {}  # (the storey's scene, kept alive; its world)
    try:
        for scene, ep in episodes:
            floor = scene.for_start(episode=ep)
            key = (floor.name, id(floor.walkable))
            if key not in worlds:
                worlds[key] = (floor, build_world(floor, plant=plant, plant_config=plant_config))
            result = run_episode(
                worlds[key][1].episode_io(),
                make_planner("teacher"),
                EpisodeConfig(**settings),
                episode=ep,
                video=False,
            )
            m = result.metrics
            if m is None:  # the planner was interrupted: no metrics (never with the teacher)
                raise RuntimeError(f"episode {ep.episode_id} gave no metrics")
            sr.append(m.sr)
            falls += m.falls
            ne.append(m.ne)
            ndtw.append(m.ndtw)
            collisions.append(m.collisions)
            sim_s += m.sim_time_s
            for call in result.calls:
                if call.turn is not None:
                    limit = max(2.0, 0.05 * abs(call.turn["commanded_deg"]))
                    turn_ok.append(call.turn["error_deg"] <= limit)
                    turn_max = max(turn_max, call.turn["error_deg"])
                    if call.execution_start_s is not None and call.execution_end_s is not None:
                        turn_s.append(call.execution_end_s - call.execution_start_s)
                        drift = odometry_yaw_drift(
                            result, call.execution_start_s, call.execution_end_s
                        )
                        turn_drift = max(turn_drift, drift)
                    if turn_errors is not None:
                        turn_errors.append((call.turn["error_deg"], call.turn["commanded_deg"]))
            if m.waypoint_error_m is not None:
                wp_means.append(m.waypoint_error_m["mean"])
                wp_max = max(wp_max, m.waypoint_error_m["max"])
    finally:
        for _, world in worlds.values():
            world.close()
    out = {
        "episodes": float(len(sr)),
        "sr": float(np.mean(sr)) if sr else float("nan"),
        "falls": float(falls),
        "ne_m": float(np.mean(ne)) if ne else float("nan"),
        "ndtw": float(np.mean(ndtw)) if ndtw else float("nan"),
        "collisions_per_episode": float(np.mean(collisions)) if collisions else float("nan"),
        "sim_s_per_episode": sim_s / max(1, len(sr)),
        "turns": float(len(turn_ok)),
        "turns_within_tolerance": float(np.mean(turn_ok)) if turn_ok else 1.0,
        "turn_error_deg_max": turn_max,
        "turn_s_mean": float(np.mean(turn_s)) if turn_s else 0.0,
        "turn_odometry_drift_deg_max": turn_drift,
        "waypoint_error_m_mean": float(np.mean(wp_means)) if wp_means else 0.0,
        "waypoint_error_m_max": wp_max,
        "wall_s": time.perf_counter() - t0,
    }
    met = (
        out["sr"] >= min_sr
        and (plant != "physics" or falls == 0)
        and out["turns_within_tolerance"] == 1.0
        and out["waypoint_error_m_mean"] <= WAYPOINT_ERROR_TARGET_M
    )
    out["targets_met"] = float(met)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=None, help="first N shipped episodes")
    parser.add_argument("--only", nargs="*", choices=sorted(CONFIGS), default=None)
    args = parser.parse_args(argv)
    episodes = shipped_episodes(args.episodes)
    for name in args.only or CONFIGS:
        if CONFIGS[name][0] == "physics":
            try:
                from traj_vln_mj.control.locomotion import require_policy

                require_policy()
            except Exception as exc:  # the physics extra is optional
                print(f"{name}_skipped: 1  # {exc}")
                continue
        for key, value in run_config(name, episodes).items():
            print(f"{name}_{key}: {value:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
