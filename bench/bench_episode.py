"""Benchmark: sensor path vs a bare ``mujoco.Renderer``; a teacher episode's real-time factor.

Run: ``python bench/bench_episode.py [--scene apartment_1] [--frames 60]``. Prints ``name: value``
lines. (a) RGB-D frames/s through ``RgbdSensors.render`` (RGB + depth + NaN post-processing +
pose) against a bare ``mujoco.Renderer`` doing the same two passes on the same model, camera and
size, interleaved in one run, and their ratio. (b) The real-time factor of teacher episodes
(simulated seconds / wall seconds) and the split of wall time between rendering, planning and
control. (c) ``rerun_overhead_ratio``: episode wall time with ``--rerun`` (the on-call notes and
writing ``episode.rrd``) over without, video off, the two interleaved per episode (target <= 1.3),
and the recording's size. (d) With the physics extra installed, the same teacher episodes under
``--plant physics`` (the G1 walking on its locomotion policy, video off):
``physics_real_time_factor`` (target >= 8), next to (b)'s kinematic ``real_time_factor`` of the
same run; ``--no-physics`` skips it. (e) The same under ``--plant response`` (the kinematic base
behind the G1 controller's measured response): ``response_real_time_factor`` (target >= 10);
``--no-response`` skips it. (f) ``latency_real_time_factor``: the response plant's teacher
episodes with ``--planner-latency 1.0`` (sync planning, video off; target >= 10), beside (e).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from traj_vln_mj.episode import EpisodeConfig, run_episode  # noqa: E402
from traj_vln_mj.extras import missing_extra  # noqa: E402
from traj_vln_mj.gl import require_backend  # noqa: E402
from traj_vln_mj.planners import make_planner  # noqa: E402
from traj_vln_mj.scene import load_scene  # noqa: E402
from traj_vln_mj.world import build_world  # noqa: E402


def bare_rgbd(renderer: mujoco.Renderer, data: mujoco.MjData, cam_id: int) -> None:
    """The minimum: one scene update, an RGB pass and a depth pass."""
    renderer.update_scene(data, camera=cam_id)
    renderer.render()
    renderer.enable_depth_rendering()
    renderer.render()
    renderer.disable_depth_rendering()


def bench_sensors(world, frames: int) -> dict[str, float]:
    """Interleaved rounds of the sensor path and the bare renderer (same model, camera, size)."""
    k = world.mounts["head"].intrinsics
    cam_id = world.model.camera("head").id
    require_backend()  # a bare renderer: choose the headless backend as the project does
    bare = mujoco.Renderer(world.model, height=k.height, width=k.width)
    ours_t, bare_t = 0.0, 0.0
    world.sensors.render(world.data, "head")  # warm up both
    bare_rgbd(bare, world.data, cam_id)
    for _ in range(frames):
        t0 = time.perf_counter()
        world.sensors.render(world.data, "head")
        t1 = time.perf_counter()
        bare_rgbd(bare, world.data, cam_id)
        t2 = time.perf_counter()
        ours_t += t1 - t0
        bare_t += t2 - t1
    bare.close()
    return {
        "sensor_rgbd_fps": frames / ours_t,
        "bare_renderer_rgbd_fps": frames / bare_t,
        "sensor_over_bare_fps_ratio": bare_t / ours_t,
    }


def bench_views(world, frames: int) -> dict[str, float]:
    """Milliseconds per frame of each view as the loop renders it (neck RGB, head RGB-D)."""
    out = {}
    for name, depth in (("neck", False), ("head", True)):
        world.sensors.render(world.data, name, depth=depth)
        t0 = time.perf_counter()
        for _ in range(frames):
            world.sensors.render(world.data, name, depth=depth)
        out[f"{name}_{'rgbd' if depth else 'rgb'}_ms"] = 1000 * (time.perf_counter() - t0) / frames
    return out


def bench_episodes(world, episodes, config: EpisodeConfig | None = None) -> dict[str, float]:
    """Teacher episodes without video: real-time factor and wall-time split."""
    sim, wall = 0.0, 0.0
    split = {"rendering": 0.0, "planning": 0.0, "control": 0.0}
    for ep in episodes:
        result = run_episode(
            world.episode_io(),
            make_planner("teacher"),
            config or EpisodeConfig(),
            episode=ep,
            video=False,
        )
        sim += result.metrics.sim_time_s
        wall += result.timing["total"]
        for key in split:
            split[key] += result.timing.get(key, 0.0)
    out = {"teacher_episodes": float(len(episodes)), "real_time_factor": sim / wall}
    for key, value in split.items():
        out[f"wall_share_{key}"] = value / wall
    out["wall_share_other"] = 1.0 - sum(split.values()) / wall
    out["wall_s_per_episode"] = wall / len(episodes)
    return out


def bench_rerun_overhead(world, episodes) -> dict[str, float]:
    """Teacher episodes with and without the Rerun recording (video off), interleaved: the order
    alternates per episode and the SDK is imported before any timing."""
    import tempfile

    from traj_vln_mj.viz.rerun_log import EpisodeRecording, require_rerun

    require_rerun()
    wall = {False: 0.0, True: 0.0}
    size = 0
    with tempfile.TemporaryDirectory() as tmp:
        for k, ep in enumerate(episodes):
            for rerun in (False, True) if k % 2 == 0 else (True, False):
                t0 = time.perf_counter()
                recording = EpisodeRecording(Path(tmp) / f"{k}.rrd", world) if rerun else None
                result = run_episode(
                    world.episode_io(),
                    make_planner("teacher"),
                    EpisodeConfig(),
                    episode=ep,
                    video=False,
                    on_call=recording.on_call if recording is not None else None,
                )
                if recording is not None:
                    size += recording.finish(result, scene=world.scene).stat().st_size
                wall[rerun] += time.perf_counter() - t0
    return {
        "rerun_overhead_ratio": wall[True] / wall[False],
        "rerun_mb_per_episode": size / len(episodes) / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="apartment_1")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--no-physics", action="store_true", help="skip the physics plant")
    parser.add_argument("--no-response", action="store_true", help="skip the response plant")
    args = parser.parse_args()
    scene = load_scene(args.scene)
    world = build_world(scene)
    world.plant.reset(np.asarray(scene.default_start, dtype=float))
    print(f"scene: {scene.name}")
    for name, value in {**bench_sensors(world, args.frames), **bench_views(world, 20)}.items():
        print(f"{name}: {value:.3f}")
    for name, value in bench_episodes(world, scene.episodes[: args.episodes]).items():
        print(f"{name}: {value:.3f}")
    skip = missing_extra("viz")
    if skip is None:
        for name, value in bench_rerun_overhead(world, scene.episodes[: args.episodes]).items():
            print(f"{name}: {value:.3f}")
    else:
        print(f"skipped rerun_overhead_ratio, rerun_mb_per_episode: {skip}")
    world.close()
    skip = None if args.no_physics else missing_extra("physics")
    if skip is not None:
        print(f"skipped physics_real_time_factor: {skip}")
    if not args.no_physics and skip is None:
        world = build_world(scene, plant="physics")
        for name, value in bench_episodes(world, scene.episodes[: args.episodes]).items():
            print(f"physics_{name}: {value:.3f}")
        world.close()
    if not args.no_response:
        world = build_world(scene, plant="response")
        for name, value in bench_episodes(world, scene.episodes[: args.episodes]).items():
            print(f"response_{name}: {value:.3f}")
        # (f) the same with 1 s of simulated planner latency per stage (the robot coasts and
        # stands meanwhile: more simulated time per call, the same planning work)
        latency = EpisodeConfig(planner_latency="1.0")
        rtf = bench_episodes(world, scene.episodes[: args.episodes], latency)["real_time_factor"]
        print(f"latency_real_time_factor: {rtf:.3f}")
        world.close()


if __name__ == "__main__":
    main()
