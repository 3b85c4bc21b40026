"""``--rerun``: episode.rrd read back through Rerun's reader holds the documented entities, one
set of per-call entries per planner call, both head cameras with believed mounts, and stays small.
Rerun's usage analytics are switched off for these tests (a private, disabled config)."""

from __future__ import annotations

import json
import math
import sys
import uuid
from collections import defaultdict

import cv2
import numpy as np
import pytest

pytest.importorskip("rerun")

from traj_vln_mj.errors import ConfigError  # noqa: E402
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts  # noqa: E402
from traj_vln_mj.geometry import CAMLINK_T_CAM, invert_transform  # noqa: E402
from traj_vln_mj.robot import load_mounts  # noqa: E402
from traj_vln_mj.run import main as run_main  # noqa: E402
from traj_vln_mj.viz.rerun_log import (  # noqa: E402
    INSTALL_HINT,
    achieved_velocity,
    depth_png_mm,
    require_rerun,
)

MAX_RRD_BYTES = 20 * 1024 * 1024


@pytest.fixture(scope="module", autouse=True)
def no_rerun_analytics(tmp_path_factory):
    """Point Rerun's config at a private folder whose analytics config says disabled."""
    root = tmp_path_factory.mktemp("rerun-config")
    (root / "rerun").mkdir()
    (root / "rerun" / "analytics.json").write_text(
        json.dumps({"analytics_enabled": False, "analytics_id": uuid.uuid4().hex, "metadata": {}})
    )
    mp = pytest.MonkeyPatch()
    mp.setenv("XDG_CONFIG_HOME", str(root))
    mp.setenv("XDG_DATA_HOME", str(root / "data"))
    yield
    mp.undo()


def read_rrd(path) -> dict[str, list]:
    """entity path -> list of its chunks' record batches (Rerun's reading API)."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = defaultdict(list)
    for chunk in RrdReader(path).stream().collect().stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return out


def column(batches, name) -> list:
    """All values of one component column over an entity's chunks, in sim_time order."""
    rows = []
    for rb in batches:
        if name not in rb.schema.names:
            continue
        times = (
            rb.column("sim_time").to_pylist()
            if "sim_time" in rb.schema.names
            else [0] * rb.num_rows
        )
        rows += list(zip(times, rb.column(name).to_pylist(), strict=True))
    rows.sort(key=lambda r: (r[0] is None, r[0]))
    return [v for _, v in rows]


def _result(poses, calls, instruction):
    """A stopped episode's result with these poses and calls (no goal, no metrics)."""
    from traj_vln_mj.episode import EpisodeResult
    from traj_vln_mj.outcomes import Termination

    return EpisodeResult(
        termination=Termination.STOP,
        calls=calls,
        poses=poses,
        metrics=None,
        goal=None,
        subgoals=[],
        instruction=instruction,
    )


def n_rows(batches, name) -> int:
    return sum(1 for v in column(batches, name) if v is not None)


@pytest.fixture(scope="module")
def plain_0(tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "run"
    rc = run_main(
        ["plain_room", "--episode", "plain_0", "--out", str(out), "--rerun", "--no-video"]
    )
    assert rc == 0
    episode = json.loads((out / "episode.json").read_text())
    return out, episode, read_rrd(out / "episode.rrd")


def test_recording_holds_images_pixels_waypoints_and_paths(plain_0):
    out, episode, rrd = plain_0
    calls = episode["calls"]
    down = [c for c in calls if c["stage2_text"]]
    assert len(calls) > 3 and down
    for static in (
        "/world/paths/reference",
        "/world/paths/executed",
        "/world/start",
        "/world/goal",
        "/world/goal/success_circle",
        "/world/objects",
    ):
        assert static in rrd, static
    assert any(p.startswith("/world/scene/") for p in rrd)
    # one set of per-call entries per planner call
    assert n_rows(rrd["/planner/stage1"], "TextDocument:text") == len(calls)
    assert n_rows(rrd["/planner/calls"], "TextLog:text") == len(calls)
    assert n_rows(rrd["/world/robot/neck_camera/image"], "EncodedImage:blob") == len(calls)
    # and one per look-down
    assert n_rows(rrd["/planner/stage2"], "TextDocument:text") == len(down)
    assert n_rows(rrd["/world/head_camera/rgb"], "EncodedImage:blob") == len(down)
    assert n_rows(rrd["/world/head_camera/depth"], "EncodedDepthImage:blob") == len(down)
    assert n_rows(rrd["/world/head_camera/pixels"], "LineStrips2D:strips") == len(down)
    assert n_rows(rrd["/world/waypoints/robot"], "Points3D:positions") == len(down)
    # the logged pixel trajectory and 3D waypoints are the recorded ones
    strips = column(rrd["/world/head_camera/pixels"], "LineStrips2D:strips")
    first_strip = np.asarray(strips[0][0])
    assert np.allclose(first_strip[1:], down[0]["pixels"], atol=1e-3)
    assert np.allclose(first_strip[0], [320.0, 479.0])  # drawn from the bottom centre
    points = column(rrd["/world/waypoints/robot"], "Points3D:positions")
    assert np.allclose(np.asarray(points[0]), down[0]["waypoints_world"], atol=1e-4)
    texts = column(rrd["/planner/stage1"], "TextDocument:text")
    assert [t[0] for t in texts] == [c["stage1_text"] for c in calls]
    # the robot base pose every control period, the twist commanded and achieved
    poses = episode["poses"]["values"]
    assert n_rows(rrd["/world/robot"], "Transform3D:translation") == len(poses)
    assert n_rows(rrd["/control/commanded/vx"], "Scalars:scalars") > 10
    assert n_rows(rrd["/control/achieved/vx"], "Scalars:scalars") > 10
    (summary,) = column(rrd["/episode"], "TextDocument:text")
    assert episode["instruction"] in summary[0] and "termination**: stop" in summary[0]
    # without believed mounts there is no believed camera
    assert "/world/head_camera_believed" not in rrd


def test_plain_0_recording_is_small(plain_0):
    out, _, _ = plain_0
    assert (out / "episode.rrd").stat().st_size <= MAX_RRD_BYTES
    # the same permission bits as the run folder's other files (the umask's)
    assert (out / "episode.rrd").stat().st_mode & 0o777 == (
        out / "episode.json"
    ).stat().st_mode & 0o777
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left


def test_believed_mounts_log_both_head_cameras_apart_by_the_error(tmp_path):
    true = load_mounts()
    dz, dpitch = 0.05, math.radians(3.0)
    believed = perturbed_mounts(true, "head", z=dz, pitch=dpitch)
    path = tmp_path / "believed.toml"
    path.write_text(mounts_toml(believed))
    out = tmp_path / "run"
    argv = ["plain_room", "--episode", "plain_0", "--max-calls", "2", "--no-video"]
    rc = run_main([*argv, "--out", str(out), "--rerun", "--believed-mounts", str(path)])
    assert rc not in (1, 2) and (out / "episode.rrd").is_file()  # ends at max_calls (exit 3)
    rrd = read_rrd(out / "episode.rrd")
    t_true = column(rrd["/world/head_camera"], "Transform3D:translation")
    t_bel = column(rrd["/world/head_camera_believed"], "Transform3D:translation")
    r_true = column(rrd["/world/head_camera"], "Transform3D:mat3x3")
    r_bel = column(rrd["/world/head_camera_believed"], "Transform3D:mat3x3")
    assert len(t_true) == len(t_bel) >= 1
    # the configured error, as the optical frames see it
    cam_T_cam = (
        invert_transform(CAMLINK_T_CAM)
        @ invert_transform(true["head"].parent_T_camlink)
        @ believed["head"].parent_T_camlink
        @ CAMLINK_T_CAM
    )
    want_angle = math.degrees(math.acos(np.clip((np.trace(cam_T_cam[:3, :3]) - 1) / 2, -1, 1)))
    for tt, tb, rt, rb in zip(t_true, t_bel, r_true, r_bel, strict=True):
        tt, tb = np.asarray(tt[0]), np.asarray(tb[0])
        # Rerun stores mat3x3 column-major
        rt = np.asarray(rt[0]).reshape(3, 3).T
        rb = np.asarray(rb[0]).reshape(3, 3).T
        assert np.linalg.norm(tb - tt) == pytest.approx(np.linalg.norm(cam_T_cam[:3, 3]), abs=1e-3)
        assert np.linalg.norm(tb - tt) == pytest.approx(dz, abs=1e-3)
        angle = math.degrees(math.acos(np.clip((np.trace(rt.T @ rb) - 1) / 2, -1, 1)))
        assert angle == pytest.approx(want_angle, abs=0.05)
        assert angle == pytest.approx(3.0, abs=0.05)
    # the same pixels deprojected with the true camera land elsewhere
    assert "/world/waypoints/true" in rrd


def test_a_missing_rerun_sdk_is_one_line_naming_the_extra(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    with pytest.raises(ConfigError, match="viz"):
        require_rerun()
    out = tmp_path / "run"
    rc = run_main(["plain_room", "--episode", "plain_0", "--out", str(out), "--rerun"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and INSTALL_HINT in err[0]
    assert not out.exists()


def test_achieved_velocity_is_in_the_base_frame():
    """Moving north at 0.5 m/s while turning at 0.2 rad/s: the displacement rotated into the base
    frame at each step's start (vx = 0.5 cos(0.2 t), vy = -0.5 sin(0.2 t)), wz 0.2."""
    t = np.arange(0, 1.0, 0.1)
    poses = np.c_[t, np.full_like(t, 1.0), 2.0 + 0.5 * t, math.pi / 2 + 0.2 * t]
    vel = achieved_velocity(poses)
    assert vel.shape == (len(t) - 1, 4)
    assert np.allclose(vel[:, 0], t[1:])
    assert np.allclose(vel[:, 1], 0.5 * np.cos(0.2 * t[:-1]), atol=1e-9)  # base-frame forward
    assert np.allclose(vel[:, 2], -0.5 * np.sin(0.2 * t[:-1]), atol=1e-9)
    assert np.allclose(vel[:, 3], 0.2)


def test_depth_is_16_bit_millimetres():
    depth = np.array([[0.5, 1.2345], [np.nan, 70.0]])
    mm = cv2.imdecode(np.frombuffer(depth_png_mm(depth), np.uint8), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16
    assert mm.tolist() == [[500, 1234], [0, 65535]]


def test_eval_save_runs_writes_a_recording_per_run_folder(tmp_path):
    from traj_vln_mj.episode import EpisodeConfig
    from traj_vln_mj.eval.jobs import build_jobs
    from traj_vln_mj.eval.worker import EvalWorker, WorkerSettings

    (job,) = [j for j in build_jobs(["plain_room"]) if j.episode_id == "plain_1"]
    settings = WorkerSettings(
        planner="teacher",
        episode=EpisodeConfig(max_calls=3),
        runs_dir=str(tmp_path / "runs"),
        rerun=True,
    )
    worker = EvalWorker(settings)
    try:
        rec = worker.run(job)
    finally:
        worker.close()
    assert rec["status"] == "ok", rec.get("error")
    run_dir = tmp_path / "runs" / "plain_room" / "plain_1" / "w1"
    calls = json.loads((run_dir / "episode.json").read_text())["calls"]
    rrd = read_rrd(run_dir / "episode.rrd")
    assert n_rows(rrd["/planner/stage1"], "TextDocument:text") == len(calls)


def test_eval_rerun_needs_save_runs(tmp_path, capsys):
    from traj_vln_mj.eval.__main__ import main as eval_main

    rc = eval_main(["plain_room", "--out", str(tmp_path / "ev"), "--rerun", "--no-progress"])
    assert rc == 2 and "--save-runs" in capsys.readouterr().err
    assert not (tmp_path / "ev").exists()


def test_a_large_scene_is_shown_as_its_walkable_map(tmp_path, monkeypatch):
    """Over MESH_FACE_LIMIT triangles the mesh is left out; the walkable map lies on the floor."""
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.viz import rerun_log
    from traj_vln_mj.world import build_world

    monkeypatch.setattr(rerun_log, "MESH_FACE_LIMIT", 10)
    world = build_world(load_scene("plain_room"))
    try:
        result = _result(np.array([[0.0, 1.0, 1.0, 0.0], [0.1, 1.05, 1.0, 0.0]]), [], "stand still")
        path = rerun_log.EpisodeRecording(tmp_path / "episode.rrd", world).finish(result)
    finally:
        world.close()
    rrd = read_rrd(path)
    assert "/world/scene/walkable_map" in rrd
    assert not [p for p in rrd if p.startswith("/world/scene/part")]
    (texture,) = column(rrd["/world/scene/walkable_map"], "Mesh3D:albedo_texture_buffer")
    assert len(texture[0]) == world.scene.walkable.free.size * 3  # the map, one RGB texel a cell


def test_an_episode_io_is_recorded_from_the_robots_own_camera_model(tmp_path):
    """What deploy hands the loop (an EpisodeIO: plant, frames, the robot's cameras) records too."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.viz.rerun_log import EpisodeRecording
    from traj_vln_mj.world import build_world

    world = build_world(load_scene("plain_room"))
    try:
        io = world.episode_io()
        recording = EpisodeRecording(tmp_path / "episode.rrd", io)
        episode = world.scene.episodes[1]
        result = run_episode(
            io,
            make_planner("teacher"),
            EpisodeConfig(max_calls=3),
            episode=episode,
            video=False,
            on_call=recording.on_call,
        )
        path = recording.finish(result)
        neck = world.base_T_cam("neck")
    finally:
        world.close()
    rrd = read_rrd(path)
    assert n_rows(rrd["/planner/stage1"], "TextDocument:text") == len(result.calls) == 3
    (t_neck, *_) = column(rrd["/world/robot/neck_camera"], "Transform3D:translation")
    assert np.allclose(t_neck[0], neck[:3, 3], atol=1e-3)  # float32, joint state of another time


def test_pixels_without_depth_are_logged_as_skipped_with_the_reason(tmp_path):
    from traj_vln_mj.episode import CallRecord
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.sensors import Frame
    from traj_vln_mj.viz.rerun_log import EpisodeRecording
    from traj_vln_mj.world import build_world

    world = build_world(load_scene("plain_room"))
    try:
        k = world.mounts["head"].intrinsics
        depth = np.full((k.height, k.width), 2.0)
        depth[:100] = np.nan  # no depth in the top rows
        frame = Frame(
            camera="head",
            rgb=np.zeros((k.height, k.width, 3), np.uint8),
            depth=depth,
            intrinsics=k,
            world_T_cam=np.eye(4),
            time=0.0,
        )
        record = CallRecord(
            index=0,
            pose_before=[1.0, 1.0, 0.0],
            stage1_text="↓",
            stage2_text="[0.5,0.1] [0.5,0.8]",
            pixels=[[320.0, 50.0], [320.0, 400.0]],
            waypoints_world=[[9.0, 9.0, 0.0]],
            skipped_pixels=1,
            executed="trajectory: 1 of 1 waypoints",
            down_frame=frame,
        )
        recording = EpisodeRecording(tmp_path / "episode.rrd", world)
        recording.on_call(record)
        result = _result(np.array([[0.0, 1.0, 1.0, 0.0]]), [record], "look down")
        rrd = read_rrd(recording.finish(result))
    finally:
        world.close()
    (skipped,) = column(rrd["/world/head_camera/skipped"], "Points2D:positions")
    (labels,) = column(rrd["/world/head_camera/skipped"], "Points2D:labels")
    assert np.allclose(skipped, [[320.0, 50.0]]) and labels == ["no valid depth"]
    (strip,) = column(rrd["/world/head_camera/pixels"], "LineStrips2D:strips")
    assert np.allclose(strip[0], [[320.0, k.height - 1.0], [320.0, 400.0]])
    # the valid pixel deprojected with the true camera (identity pose, 2 m depth) differs from
    # what the robot recorded, so both are there
    (true_pts,) = column(rrd["/world/waypoints/true"], "Points3D:positions")
    assert np.allclose(np.asarray(true_pts)[0, 2], 2.0, atol=1e-6)
    (line,) = column(rrd["/planner/calls"], "TextLog:text")
    assert "1 pixels skipped: no valid depth" in line[0]


def test_collisions_and_falls_are_events_at_their_control_period(tmp_path):
    """Each control period in collision is one 'collision' event at its simulated time (a plant
    wrapped here reports every 5th period in collision and a fall at the 12th)."""
    from traj_vln_mj.control.base import PlantStep
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.viz.rerun_log import EpisodeRecording
    from traj_vln_mj.world import build_world

    world = build_world(load_scene("plain_room"))
    apply = world.plant.apply
    count = {"n": 0}

    def flaky_apply(twist, dt):
        step = apply(twist, dt)
        count["n"] += 1
        return PlantStep(step.pose2d, count["n"] % 5 == 0, count["n"] == 12)

    world.plant.apply = flaky_apply
    try:
        recording = EpisodeRecording(tmp_path / "episode.rrd", world)
        result = run_episode(
            world,
            make_planner("teacher"),
            EpisodeConfig(max_calls=6),
            episode=world.scene.episodes[1],
            video=False,
            on_call=recording.on_call,
        )
        path = recording.finish(result)
    finally:
        world.close()
    assert str(result.termination) == "fell" and len(result.fall_times) == 1
    assert len(result.collision_times) == 2  # periods 5 and 10
    events = read_rrd(path)["/events"]
    texts = [v[0] for v in column(events, "TextLog:text")]
    assert texts.count("collision") == 2 and texts.count("the robot fell") == 1
    times = [t for rb in events for t in rb.column("sim_time").to_pylist()]
    for t in result.collision_times + result.fall_times:
        assert any(abs(_seconds(x) - t) < 1e-6 for x in times if x is not None)


def _seconds(t) -> float:
    """A sim_time cell (a timedelta or integer nanoseconds) in seconds."""
    return t.total_seconds() if hasattr(t, "total_seconds") else float(t) * 1e-9
