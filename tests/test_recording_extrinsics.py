"""Acceptance: `extrinsics fit` reads a recording of the rendered calibration target (written
through the recorder: RealSense .db3 + state.jsonl) the way it reads rendered frames, joint states
included, and recovers a +3 deg / +5 cm head mount error within 0.2 deg / 5 mm."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.fit import params_from_base_T_cam
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts
from traj_vln_mj.robot import PinocchioCameras, load_mounts

pytest.importorskip("pyrealsense2", exc_type=ImportError)

DEG = math.pi / 180
#: The robot leans its torso while recording: a reader that dropped the joint states would put
#: the head camera 4 degrees off.
JOINTS = {"waist_pitch_joint": 4 * DEG}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A recording of the calibration target rendered with the TRUE mounts (3 head frames, the
    robot's state beside each), and believed mounts with pitch +3 deg and height +5 cm."""
    from traj_vln_mj.extrinsics.calibration_scene import build_rig
    from traj_vln_mj.recording import RecordingWriter, StateSample

    folder = tmp_path_factory.mktemp("calib")
    rig = build_rig(load_mounts(), joints=JOINTS)
    try:
        frame, body = rig.render("head"), rig.body_state()
        true_T = rig.base_T_cam("head")
    finally:
        rig.close()
    with RecordingWriter(folder / "rec", source="calibration test") as writer:
        for i in range(3):
            wall = 1.8e9 + 0.5 * i
            writer.frame(frame, wall=wall)
            writer.state(
                StateSample(wall=wall, time=0.5 * i, event="frame", odometry=(0, 0, 0), body=body)
            )
    wrong = perturbed_mounts(load_mounts(), "head", pitch=3 * DEG, z=0.05)
    wrong_path = folder / "wrong.toml"
    wrong_path.write_text(mounts_toml(wrong, "pitch +3 deg, height +5 cm"))
    return folder / "rec", wrong_path, body, true_T


def test_extrinsics_fit_recovers_the_mount_from_a_recording(recorded, tmp_path, capsys):
    from traj_vln_mj.extrinsics.__main__ import main

    rec, wrong_path, body, true_T = recorded
    code = main(
        ["fit", "--frames", str(rec), "--mounts", str(wrong_path), "--out", str(tmp_path / "o")]
    )
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert report["mode"] == "6dof" and "head frame 3 of 3" in report["source"]
    # the joint states of the recording reached the robot's own kinematics
    np.testing.assert_allclose(
        PinocchioCameras(mounts=load_mounts()).base_T_cam("head", body), true_T, atol=1e-6
    )
    fitted = PinocchioCameras(mounts=load_mounts(tmp_path / "o" / "mounts.toml"))
    believed = PinocchioCameras(mounts=load_mounts(wrong_path))
    before = params_from_base_T_cam(believed.base_T_cam("head", body))
    after = params_from_base_T_cam(fitted.base_T_cam("head", body))
    truth = params_from_base_T_cam(true_T)
    assert abs(before[2] - truth[2]) > 0.04 and abs(before[4] - truth[4]) > 2.5 * DEG
    assert np.all(np.abs(after[:3] - truth[:3]) < 0.005)  # x, y, height within 5 mm
    assert np.all(np.abs(after[3:] - truth[3:]) < 0.2 * DEG)  # roll, pitch, yaw within 0.2 deg


def test_a_recording_frame_that_does_not_exist_is_bad_input(recorded, tmp_path, capsys):
    from traj_vln_mj.extrinsics.__main__ import main

    rec, wrong_path, _, _ = recorded
    argv = ["fit", "--frames", str(rec), "--mounts", str(wrong_path), "--out", str(tmp_path / "o")]
    assert main([*argv, "--recording-frame", "3"]) == 2
    assert "has 3 head frame(s); frame 3 is not one" in capsys.readouterr().err
    assert main([*argv, "--camera", "neck"]) == 2
    assert "no camera 'neck'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
