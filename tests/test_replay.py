"""replay: a planner re-asked on recorded frames gives what the live run got. A simulated episode
recorded through record_io replays to the same answers and the same deprojected waypoints (depth
in mm, base_T_cam from the recorded body state); a twin-made deploy recording replays to the
live run's answers with the tiny VLM (greedy); the PNGs and replay.json are written whole."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.planners.base import ExecutionMode

pytest.importorskip("pyrealsense2", exc_type=ImportError)

MOUNTS = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"
SCRIPT_SPEC = "test-replay-script"
#: The keys of every call in replay.json (as before replay shared the loop's conversation).
REPLAY_CALL_KEYS = [
    "index",
    "forward_time",
    "down_time",
    "stage1_text",
    "stage1_parsed",
    "stage2_text",
    "pixels_norm",
    "pixels",
    "waypoints_base",
    "waypoints_odom",
    "skipped_pixels",
    "pixel_ok",
    "base_T_cam",
    "state_gap_s",
    "attempts",
    "error",
    "live_stage1",
    "live_stage2",
    "matches_live",
    "image",
]


def _down_shade_answer(request: Any) -> str:
    """A two-point trajectory that depends on the down image (another frame, another answer)."""
    shade = float(request.down.mean()) / 255.0
    return f"[0.5,0.9] [{0.35 + 0.3 * shade:.3f},0.7]"


def _scripted(spec: str = SCRIPT_SPEC, **_: object) -> ScriptedPlanner:
    """Looks down on even calls, turns left on odd ones (answers that depend on the request)."""
    return ScriptedPlanner(
        lambda request: "↓" if request.call_index % 2 == 0 else "←", _down_shade_answer
    )


@pytest.fixture()
def scripted():
    from traj_vln_mj.planners.registry import _REGISTRY, register_planner

    register_planner(SCRIPT_SPEC, lambda: _scripted)
    yield SCRIPT_SPEC
    _REGISTRY[:] = [e for e in _REGISTRY if e.name != SCRIPT_SPEC]


def test_replay_of_a_recorded_episode_gives_its_answers_and_its_waypoints(scripted, tmp_path):
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.recording import RecordingPlanner, RecordingWriter, record_io
    from traj_vln_mj.replay import main
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    world = build_world(load_scene("plain_room"))
    try:
        writer = RecordingWriter(
            tmp_path / "rec", instruction="walk to the blue box", mounts=MOUNTS
        )
        io = record_io(world.episode_io(), writer)
        result = run_episode(
            io,
            RecordingPlanner(_scripted(), writer),
            EpisodeConfig(max_calls=4, execution=ExecutionMode.TRAJECTORY),
            instruction="walk to the blue box",
            start=(2.0, 2.0, 0.0),
        )
        writer.close()
    finally:
        world.close()
    live = result.calls
    assert [c.stage1_text for c in live] == ["↓", "←", "↓", "←"]
    assert all(live[i].waypoints_base for i in (0, 2))  # two trajectories deprojected live
    assert main([str(tmp_path / "rec"), "--planner", scripted, "--out", str(tmp_path / "r")]) == 0
    rep = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert rep["matches_live"] is True and rep["instruction"] == "walk to the blue box"
    calls = rep["calls"]
    assert all(list(c) == REPLAY_CALL_KEYS for c in calls)  # replay.json's calls unchanged
    assert [c["stage1_text"] for c in calls] == [c.stage1_text for c in live]
    assert [c["stage2_text"] for c in calls] == [c.stage2_text for c in live]
    for c, lc in zip(calls, live, strict=True):
        assert c["matches_live"] is True and c["error"] is None
        img = cv2.imread(str(tmp_path / "r" / c["image"]))
        assert img is not None and img.shape[1] == (1280 if lc.stage2_text else 640)
        if lc.waypoints_base is None:
            assert c["waypoints_base"] is None
            continue
        # the same pixels, and the same base-frame waypoints up to the mm depth of the recording
        np.testing.assert_allclose(c["pixels"], lc.pixels, atol=1e-3)
        np.testing.assert_allclose(c["base_T_cam"], lc.base_T_cam, atol=1e-9)
        np.testing.assert_allclose(c["waypoints_base"], lc.waypoints_base, atol=2e-3)
        assert c["state_gap_s"] < 1e-3
        # and in the odometry frame of the pose the robot had when it looked down
        np.testing.assert_allclose(c["waypoints_odom"], lc.waypoints_world, atol=2e-3)


def test_a_recording_without_planner_requests_replays_every_nth_forward_frame(scripted, tmp_path):
    from traj_vln_mj.control.follower import Twist
    from traj_vln_mj.recording import Recording, RecordingWriter, record_io
    from traj_vln_mj.replay import main
    from traj_vln_mj.robot.constants import G1
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    world = build_world(load_scene("plain_room"))
    try:
        with RecordingWriter(tmp_path / "rec") as writer:  # a camera carried around: no calls
            io = record_io(world.episode_io(), writer)
            io.plant.reset(np.array([2.0, 2.0, 0.0]))
            for _ in range(4):
                io.frames.frame(G1.NECK_CAMERA)
                io.frames.frame(G1.HEAD_CAMERA)
                io.plant.apply(Twist(0.0, 0.0, 0.5), 0.1)
    finally:
        world.close()
    argv = [str(tmp_path / "rec"), "--planner", scripted, "--out", str(tmp_path / "r")]
    assert main([*argv, "--every", "2", "--instruction", "walk ahead"]) == 0
    rep = json.loads((tmp_path / "r" / "replay.json").read_text())
    calls = rep["calls"]
    assert len(calls) == 2 and rep["matches_live"] is None  # frames 0 and 2; nothing to compare
    assert [c["stage1_text"] for c in calls] == ["↓", "←"]
    assert all(c["matches_live"] is None for c in calls)
    assert calls[0]["waypoints_base"] and calls[0]["state_gap_s"] < 1e-3
    necks = [r.frame.time for r in Recording.open(tmp_path / "rec").frames((G1.NECK_CAMERA,))]
    assert [c["forward_time"] for c in calls] == pytest.approx([necks[0], necks[2]], abs=1e-6)
    # the down frame nearest in time: the one taken right after the forward frame
    assert necks[0] < calls[0]["down_time"] < necks[1]


def test_replay_refuses_bad_input_and_writes_nothing(scripted, tmp_path, capsys):
    from traj_vln_mj.replay import main

    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "episode.json").write_text(json.dumps({"config": {"deploy": {}}}))
    assert main([str(tmp_path / "run"), "--planner", scripted, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "recorded no frames" in err and len(err.splitlines()) == 1
    assert main([str(tmp_path), "--planner", scripted, "--out", str(tmp_path / "o")]) == 2
    assert "neither a recording" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_replay_on_a_twin_made_recording_gives_the_live_answers(tmp_path_factory, tmp_path):
    from tests.tiny_support import tiny_card
    from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin

    require_sdk()
    card = tiny_card(tmp_path_factory, "qwen3vl")
    twin = start_twin(tmp_path / "twin", "plain_room", "--start", "2", "2", "0", "--fsm", "500")
    try:
        cmd = [
            sys.executable, "-m", "traj_vln_mj.deploy", "walk to the door", "--planner", str(card),
            "--mounts", str(MOUNTS), "--iface", IFACE, "--domain", str(DOMAIN),
            "--camera", "twin", "--frames-url", twin.frames_url, "--out", str(tmp_path / "run"),
            "--record", str(tmp_path / "rec"), "--max-calls", "3", "--no-video",
        ]  # fmt: skip
        env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    finally:
        twin.stop()
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    assert episode["calls"], proc.stderr
    rec = json.loads((tmp_path / "rec" / "recording.json").read_text())
    assert rec["source"] == "deploy" and rec["instruction"] == "walk to the door"
    out = subprocess.run(
        [sys.executable, "-m", "traj_vln_mj.replay", str(tmp_path / "run"), "--planner", str(card),
         "--out", str(tmp_path / "replay")],
        capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    rep = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert [c["stage1_text"] for c in rep["calls"]] == [c["stage1_text"] for c in episode["calls"]]
    assert [c["stage2_text"] for c in rep["calls"]] == [c["stage2_text"] for c in episode["calls"]]
    assert rep["matches_live"] is True and rep["run"] == str(tmp_path / "run")
