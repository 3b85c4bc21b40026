"""Turns on the physics plant: how still the standing G1 stands, and how its turns settle.

Run: ``python bench/physics_turns.py [--episodes N] [--no-baseline]``. Prints ``name: value``
lines for the shipped physics plant (prefix ``shipped_``) and, unless ``--no-baseline``, in the
same run for the baseline ``noslip_iterations=0`` (MuJoCo's default soft friction, the plant
before the fix; prefix ``baseline_``):

- ``creep_deg_per_s``: mean true yaw rate (deg/s, signed, counterclockwise positive) of the robot
  standing on a zero command from 0.5 s to 2.5 s after a 1.5 s turn at 0.5 rad/s (mean over a
  left and a right turn); ``creep_late_deg_per_s``: the same from 2.5 s to 4.5 s;
  ``sole_slip_mm_per_s``: the mean speed of the soles over the same first window;
- ``turn_error_deg_15`` ... ``_90``: |settled true yaw change - commanded| of the scripted
  15, 30, 45 and 90 degree turns on plain_room's plain_0 (as ``tests/test_timing_turns.py``);
- ``turns``, ``turns_within_tolerance`` (share within max(2 deg, 5 %) of the commanded angle),
  ``turns_missed``, ``worst_turn_error_deg``: the teacher over the first N shipped episodes
  (``--episodes``, default all; 0 skips) and the four scripted turns; with ``sr`` and ``falls`` of
  the teacher's episodes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from timing_suite import run_config, shipped_episodes  # noqa: E402

import traj_vln_mj  # noqa: E402,F401  (headless GL backend first)
from traj_vln_mj.control.follower import Twist  # noqa: E402
from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig  # noqa: E402
from traj_vln_mj.episode import EpisodeConfig, run_episode  # noqa: E402
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig  # noqa: E402
from traj_vln_mj.scene import load_scene  # noqa: E402
from traj_vln_mj.world import World, build_world  # noqa: E402

#: The scripted turns: 15, 30, 45 and 90 degrees, alternating sides, then STOP.
TURN_ANSWERS = ("←", "→→", "←←←", "→→→→→→", "STOP")
TURN_ANGLES_DEG = (15, 30, 45, 90)


class ScriptedTurns:
    """A planner answering :data:`TURN_ANSWERS` in order (then STOP)."""

    name = "scripted_turns"
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def __init__(self) -> None:
        self.images = ImageConfig(history_count=2)
        self.calls = 0

    def reset(self, instruction: str) -> None:
        self.calls = 0

    def stage1(self, request: object) -> str:
        self.calls += 1
        return TURN_ANSWERS[min(self.calls - 1, len(TURN_ANSWERS) - 1)]

    def stage2(self, request: object) -> str:
        return "[0.5,0.9]"

    def close(self) -> None:
        pass


def within(error_deg: float, commanded_deg: float) -> bool:
    """Whether a settled turn is within max(2 deg, 5 % of the commanded angle)."""
    return error_deg <= max(2.0, 0.05 * abs(commanded_deg))


def _sole_xy(plant: PhysicsPlant) -> np.ndarray:
    """World xy (m) of both soles' bodies, (2, 2)."""
    ids = [plant.model.body(n).id for n in ("left_ankle_roll_link", "right_ankle_roll_link")]
    return plant.data.xpos[ids, :2].copy()


def creep(plant: PhysicsPlant, start: np.ndarray) -> dict[str, float]:
    """Yaw rates (deg/s) and sole speed (mm/s) of the robot standing after a turn (module doc)."""
    early, late, slip = [], [], []
    dt = 0.02
    for wz in (0.5, -0.5):
        plant.reset(start)
        for _ in range(int(1.5 / dt)):
            plant.apply(Twist(0.0, 0.0, wz), dt)
        yaws, soles = [], []
        for _ in range(int(4.5 / dt)):
            plant.apply(Twist(), dt)
            yaws.append(float(plant.true_pose2d()[2]))
            soles.append(_sole_xy(plant))
        yaw = np.degrees(np.unwrap(yaws))
        i05, i25, i45 = (int(t / dt) - 1 for t in (0.5, 2.5, 4.5))
        early.append((yaw[i25] - yaw[i05]) / 2.0)
        late.append((yaw[i45] - yaw[i25]) / 2.0)
        moved = np.linalg.norm(np.diff(np.asarray(soles[i05 : i25 + 1]), axis=0), axis=-1)
        slip.append(1000.0 * float(moved.sum(axis=0).mean()) / 2.0)
    return {
        "creep_deg_per_s": float(np.mean(early)),
        "creep_late_deg_per_s": float(np.mean(late)),
        "sole_slip_mm_per_s": float(np.mean(slip)),
    }


def scripted_turns(world: World) -> list[dict]:
    """The settled records of the scripted turns on plain_0."""
    episode = {e.episode_id: e for e in load_scene("plain_room").episodes}["plain_0"]
    result = run_episode(
        world.episode_io(),
        ScriptedTurns(),
        EpisodeConfig(max_calls=len(TURN_ANSWERS)),
        episode=episode,
        video=False,
    )
    return [c.turn for c in result.calls if c.turn is not None]


def measure(config: PhysicsPlantConfig, episodes: list) -> dict[str, float]:
    """Every figure of the module doc for one plant configuration."""
    out: dict[str, float] = {}
    scene = load_scene("plain_room")
    world = build_world(scene, plant="physics", plant_config=config)
    try:
        plant = world.plant
        if not isinstance(plant, PhysicsPlant):
            raise TypeError(f"build_world gave a {type(plant).__name__}, not a PhysicsPlant")
        episode = {e.episode_id: e for e in scene.episodes}["plain_0"]
        out.update(creep(plant, np.array([*episode.start[:2], episode.start_yaw])))
        turns = scripted_turns(world)
    finally:
        world.close()
    errors = [(t["error_deg"], t["commanded_deg"]) for t in turns]
    for angle, (err, _) in zip(TURN_ANGLES_DEG, errors, strict=False):
        out[f"turn_error_deg_{angle}"] = err
    if episodes:
        suite = run_config("physics", episodes, plant_config=config, turn_errors=errors)
        out["sr"], out["falls"] = suite["sr"], suite["falls"]
    ok = [within(e, c) for e, c in errors]
    out["turns"] = float(len(ok))
    out["turns_within_tolerance"] = float(np.mean(ok)) if ok else 1.0
    out["turns_missed"] = float(len(ok) - sum(ok))
    out["worst_turn_error_deg"] = max((e for e, _ in errors), default=0.0)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=None, help="first N shipped episodes")
    parser.add_argument("--no-baseline", action="store_true", help="the shipped plant only")
    args = parser.parse_args(argv)
    from traj_vln_mj.control.locomotion import require_policy

    require_policy()
    episodes = shipped_episodes(args.episodes) if args.episodes != 0 else []
    configs = {"shipped": PhysicsPlantConfig()}
    if not args.no_baseline:
        configs["baseline"] = PhysicsPlantConfig(noslip_iterations=0)
    for prefix, config in configs.items():
        t0 = time.perf_counter()
        for key, value in measure(config, episodes).items():
            print(f"{prefix}_{key}: {value:.4f}", flush=True)
        print(f"{prefix}_wall_s: {time.perf_counter() - t0:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
