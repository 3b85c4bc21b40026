"""The runner's mismatch mode: render with the true mounts, deproject with the believed ones."""

from __future__ import annotations

import json
import math

import numpy as np

from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planners import make_planner
from traj_vln_mj.robot import load_mounts
from traj_vln_mj.run import main as run_main
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world


def _first_waypoints(result):
    call = next(c for c in result.calls if c.waypoints_world)
    return np.asarray(call.waypoints_world), call


def test_believed_mounts_move_the_waypoints():
    scene = load_scene("plain_room")
    true = load_mounts()
    believed = perturbed_mounts(true, "head", pitch=math.radians(3), z=0.05)
    world = build_world(scene, mounts=true)
    ep = scene.episodes[0]
    cfg = EpisodeConfig(max_calls=2)
    try:
        right = run_episode(world, make_planner("teacher"), cfg, episode=ep, video=False)
        wrong = run_episode(
            world, make_planner("teacher"), cfg, episode=ep, video=False, believed_mounts=believed
        )
    finally:
        world.close()
    wp_right, c_right = _first_waypoints(right)
    wp_wrong, c_wrong = _first_waypoints(wrong)
    # same image, same pixels: only the deprojection differs
    np.testing.assert_allclose(c_right.pixels, c_wrong.pixels)
    n = min(len(wp_right), len(wp_wrong))
    shift = np.linalg.norm(wp_right[:n] - wp_wrong[:n], axis=1)
    assert shift.min() > 0.02
    assert np.all(np.abs(wp_right[:, 2]) < 0.01)  # true mounts: on the floor
    assert np.any(np.abs(wp_wrong[:, 2]) > 0.03)  # believed ones lift them off it


def test_run_cli_believed_mounts_end_to_end(tmp_path):
    believed = perturbed_mounts(load_mounts(), "head", pitch=math.radians(3))
    path = tmp_path / "believed.toml"
    path.write_text(mounts_toml(believed))
    outs = {}
    for name, extra in (("right", []), ("wrong", ["--believed-mounts", str(path)])):
        out = tmp_path / name
        rc = run_main(
            [
                "plain_room",
                "--episode",
                "plain_0",
                "--max-calls",
                "2",
                "--no-video",
                "--out",
                str(out),
                *extra,
            ]
        )
        outs[name] = json.loads((out / "episode.json").read_text())
        assert rc == Termination(outs[name]["termination"]).exit_code
    w = [
        np.asarray(next(c for c in outs[k]["calls"] if c["waypoints_world"])["waypoints_world"])
        for k in ("right", "wrong")
    ]
    assert np.linalg.norm(w[0][0] - w[1][0]) > 0.02
    assert "believed.toml" in json.dumps(outs["wrong"]["config"])


def test_believed_intrinsics_move_the_waypoints():
    """A believed cx or fy off by 30 px deprojects the same pixels to other floor points."""
    scene = load_scene("plain_room")
    true = load_mounts()
    world = build_world(scene, mounts=true)
    ep = scene.episodes[0]
    cfg = EpisodeConfig(max_calls=2)
    try:
        runs = {
            name: run_episode(
                world,
                make_planner("teacher"),
                cfg,
                episode=ep,
                video=False,
                believed_mounts=perturbed_mounts(true, "head", **delta) if delta else None,
            )
            for name, delta in (("right", {}), ("cx", {"cx": 30.0}), ("fy", {"fy": 30.0}))
        }
    finally:
        world.close()
    wp_right, c_right = _first_waypoints(runs["right"])
    for name in ("cx", "fy"):
        wp, call = _first_waypoints(runs[name])
        np.testing.assert_allclose(call.pixels, c_right.pixels)  # same answer, same pixels
        n = min(len(wp), len(wp_right))
        # today's bug (the frame's true K used) gives exactly 0 everywhere
        assert np.linalg.norm(wp[:n] - wp_right[:n], axis=1).max() > 0.02, name
