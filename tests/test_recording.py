"""The recording format: a simulated robot's frames and states written through record_io (the
RealSense writer + state.jsonl) read back in time order, each frame paired with the state nearest
in time; unfinished or malformed folders are one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.robot.constants import G1

pytest.importorskip("pyrealsense2", exc_type=ImportError)


@pytest.fixture(scope="module")
def world():
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    w = build_world(load_scene("plain_room"))
    yield w
    w.close()


def _record(world, folder, calls: int = 3):
    from traj_vln_mj.recording import RecordingWriter, record_io

    writer = RecordingWriter(folder, instruction="walk ahead", source="test")
    io = record_io(world.episode_io(), writer)
    io.plant.reset(np.asarray(world.scene.default_start, dtype=np.float64))
    taken = []
    for _ in range(calls):
        taken.append((io.frames.frame(G1.NECK_CAMERA, depth=False), io.plant.odometry()))
        taken.append((io.frames.frame(G1.HEAD_CAMERA, depth=True), io.plant.odometry()))
        for _ in range(3):
            io.plant.apply(Twist(0.3, 0.0, 0.2), 0.1)
    writer.close()
    return taken


def test_a_recorded_episode_reads_back_in_order_with_the_state_of_each_frame(world, tmp_path):
    from traj_vln_mj.recording import Recording

    taken = _record(world, tmp_path / "rec")
    rec = Recording.open(tmp_path / "rec")
    assert set(rec.cameras) == {G1.NECK_CAMERA, G1.HEAD_CAMERA}
    assert rec.instruction == "walk ahead"
    assert rec.manifest["frames"] == {G1.NECK_CAMERA: 3, G1.HEAD_CAMERA: 3}
    events = [s.event for s in rec.states]
    assert events[0] == "reset" and events.count("apply") == 9 and events.count("frame") == 6
    got = list(rec.frames())
    assert [r.frame.camera for r in got] == [f.camera for f, _ in taken]  # time order
    for r, (f, odom) in zip(got, taken, strict=True):
        np.testing.assert_array_equal(r.frame.rgb, f.rgb)
        assert r.state is not None and r.state.event == "frame"
        assert r.state.camera == f.camera and r.state_gap < 1e-3
        np.testing.assert_allclose(r.state.odometry, odom, atol=1e-12)
        ok = np.isfinite(f.depth)
        assert np.array_equal(np.isfinite(r.frame.depth), ok)
        if ok.any():
            assert np.max(np.abs(r.frame.depth[ok] - f.depth[ok])) <= 0.0005 + 1e-6
    # the robot moved between calls, and the commands are recorded with the state after them
    applies = [s for s in rec.states if s.event == "apply"]
    assert all(s.command == pytest.approx((0.3, 0.0, 0.2)) for s in applies)
    assert applies[-1].odometry[0] != pytest.approx(applies[0].odometry[0])
    joints = rec.states[0].body.joint_positions
    assert set(G1.JOINT_NAMES) <= set(joints)


def test_state_at_pairs_the_nearest_sample_in_time(tmp_path):
    from traj_vln_mj.recording import Recording, StateSample
    from traj_vln_mj.robot.body_state import BodyState

    states = [
        StateSample(wall=w, time=w, event="apply", odometry=(w, 0.0, 0.0), body=BodyState())
        for w in (10.0, 11.0, 13.0)
    ]
    rec = Recording(folder=tmp_path, manifest={}, states=states)
    assert rec.state_at(11.4)[0].wall == 11.0
    assert rec.state_at(12.1)[0].wall == 13.0
    s, gap = rec.state_at(2.0)
    assert s.wall == 10.0 and gap == pytest.approx(8.0)
    assert Recording(folder=tmp_path, manifest={}).state_at(1.0) == (None, float("inf"))


def test_unfinished_and_malformed_recordings_are_one_line_errors(world, tmp_path):
    from traj_vln_mj.recording import Recording, RecordingError, RecordingWriter

    folder = tmp_path / "rec"
    _record(world, folder, calls=1)
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="not a finished recording"):
        Recording.open(tmp_path / "empty")
    with pytest.raises(RecordingError, match="not empty"):
        RecordingWriter(folder)
    lines = (folder / "state.jsonl").read_text().splitlines()
    bad = json.loads(lines[1])
    del bad["imu"]
    (folder / "state.jsonl").write_text("\n".join([lines[0], json.dumps(bad)]) + "\n")
    with pytest.raises(RecordingError, match=r"state.jsonl:2: malformed state line"):
        Recording.open(folder)


def test_an_aborted_recording_leaves_nothing(world, tmp_path):
    from traj_vln_mj.recording import RecordingWriter

    with pytest.raises(RuntimeError), RecordingWriter(tmp_path / "rec") as writer:
        writer.frame(world.frames.frame(G1.HEAD_CAMERA))
        raise RuntimeError("boom")
    assert not (tmp_path / "rec").exists()


@pytest.mark.slow
def test_capture_records_the_twins_frames_with_its_joint_states_over_dds(tmp_path):
    """The twin writes the format too: `recording capture --camera twin --iface lo` stores its
    rendered head and neck frames, each with the state the robot publishes on rt/lowstate."""
    import subprocess
    import sys

    from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin
    from traj_vln_mj.recording import Recording

    require_sdk()
    twin = start_twin(tmp_path / "twin", "plain_room", "--start", "2", "2", "0.5", "--fsm", "500")
    try:
        out = subprocess.run(
            [sys.executable, "-m", "traj_vln_mj.recording", "capture", str(tmp_path / "rec"),
             "--camera", "twin", "--frames-url", twin.frames_url, "--iface", IFACE,
             "--domain", str(DOMAIN), "--count", "2", "--period", "0"],
            capture_output=True, text=True, timeout=120,
        )  # fmt: skip
    finally:
        twin.stop()
    assert out.returncode == 0, out.stderr
    rec = Recording.open(tmp_path / "rec")
    assert rec.manifest["frames"] == {G1.NECK_CAMERA: 2, G1.HEAD_CAMERA: 2}
    got = list(rec.frames())
    assert [r.frame.camera for r in got] == [G1.NECK_CAMERA, G1.HEAD_CAMERA] * 2
    for r in got:
        assert r.state is not None and r.state.camera == r.frame.camera and r.state_gap < 1e-3
        knee = r.state.body.joint_positions["left_knee_joint"]
        assert knee == pytest.approx(G1.STAND_JOINT_POSITIONS["left_knee_joint"], abs=1e-3)
        assert r.state.odometry[2] == pytest.approx(0.5, abs=1e-3)  # the twin's odometry yaw
    head = got[1].frame
    assert np.isfinite(head.depth).mean() > 0.5 and head.rgb.std() > 1.0


def test_deploy_refuses_a_record_folder_that_is_not_empty_before_anything_is_sent(tmp_path, capsys):
    from tests.twin_support import require_sdk
    from traj_vln_mj.deploy import main
    from traj_vln_mj.outcomes import BAD_INPUT_EXIT

    require_sdk()
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "old.txt").write_text("x")
    mounts = str(Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml")
    out = str(tmp_path / "r")
    argv = [
        "go",
        "--planner",
        "x",
        "--mounts",
        mounts,
        "--iface",
        "lo",
        "--out",
        out,
        "--camera",
        "twin",
    ]
    assert main([*argv, "--record", str(tmp_path / "rec")]) == BAD_INPUT_EXIT
    err = capsys.readouterr().err.strip()
    assert "recording folder" in err and "not empty" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()
