"""Acceptance: the extrinsics fit recovers a wrong head mount from frames rendered under physics.

The robot stands on its locomotion policy (settled, placed at the mat's origin): its pelvis sits
about 2 cm lower than the kinematic stand pose and is slightly tilted. The believed
``base_T_cam`` uses the body state the frame was rendered in (joint positions, pelvis roll /
pitch, pelvis height), as the real robot does with its encoders and IMU.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from traj_vln_mj.control.locomotion import LocomotionPolicyError, policy_resource  # noqa: E402
from traj_vln_mj.errors import CalibrationError  # noqa: E402
from traj_vln_mj.extrinsics.calibration_scene import build_rig  # noqa: E402
from traj_vln_mj.extrinsics.commands import gather, run_fit  # noqa: E402
from traj_vln_mj.extrinsics.frames_io import (  # noqa: E402
    PELVIS_FILE,
    RgbdFrame,
    read_frame,
    write_frame,
)
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts  # noqa: E402
from traj_vln_mj.extrinsics.target import CalibrationTarget  # noqa: E402
from traj_vln_mj.geometry import matrix_to_rpy  # noqa: E402
from traj_vln_mj.robot import G1, load_mounts  # noqa: E402

DEG = math.pi / 180
TARGET = CalibrationTarget()


@pytest.fixture(scope="module", autouse=True)
def _policy_installed():
    try:
        policy_resource()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))


@pytest.fixture(scope="module")
def wrong_path(tmp_path_factory):
    wrong = perturbed_mounts(load_mounts(), "head", pitch=3 * DEG, z=0.05)
    path = tmp_path_factory.mktemp("mounts") / "wrong.toml"
    path.write_text(mounts_toml(wrong, "pitch +3 deg, height +5 cm"))
    return path


def test_physics_rig_stands_lower_and_tilted():
    """The settled physics robot differs from the kinematic stand pose (so the body state
    matters): pelvis lower by more than 1 cm, joints away from the stand pose."""
    with build_rig(load_mounts(), TARGET, plant="physics") as rig:
        body = rig.body_state()
        assert G1.STAND_PELVIS_HEIGHT - body.pelvis_height > 0.01
        assert abs(body.pelvis_roll) < 2 * DEG and abs(body.pelvis_pitch) < 5 * DEG
        knee = body.joint_positions["left_knee_joint"]
        assert abs(knee - G1.STAND_JOINT_POSITIONS["left_knee_joint"]) > 0.1


def test_fit_recovers_pitch_and_height_under_physics(wrong_path, tmp_path):
    inputs = gather("head", wrong_path, target=TARGET, plant="physics")
    rep = run_fit(inputs, TARGET, tmp_path / "out")
    before, after = rep["before"]["error_vs_truth"], rep["after"]["error_vs_truth"]
    assert before["height_mm"] == pytest.approx(50.0, abs=2.0)
    assert before["pitch_deg"] == pytest.approx(3.0, abs=0.1)
    assert abs(after["height_mm"]) < 5.0
    assert abs(after["pitch_deg"]) < 0.2
    print(f"physics fit: after height {after['height_mm']:.2f} mm, pitch {after['pitch_deg']:.3f}")
    # the written mount (torso_link -> camera body) is the true one
    fitted = load_mounts(tmp_path / "out" / "mounts.toml")["head"].parent_T_camlink
    true = load_mounts()["head"].parent_T_camlink
    assert abs(fitted[2, 3] - true[2, 3]) < 0.005
    pitch = matrix_to_rpy(fitted[:3, :3])[1] - matrix_to_rpy(true[:3, :3])[1]
    assert abs(pitch) < 0.2 * DEG


def test_recorded_physics_frames_keep_the_pelvis_attitude(wrong_path, tmp_path):
    """A physics frame written to disk carries pelvis.json; re-read, the believed base_T_cam is
    the same as from the render (without it the fit would assume the kinematic stand pose)."""
    inputs = gather("head", wrong_path, target=TARGET, plant="physics")
    write_frame(tmp_path / "frame", inputs.frame)
    assert (tmp_path / "frame" / PELVIS_FILE).is_file()
    assert read_frame(tmp_path / "frame").pelvis == pytest.approx(inputs.frame.pelvis)
    again = gather("head", wrong_path, target=TARGET, frames=tmp_path / "frame")
    np.testing.assert_allclose(again.believed_base_T_cam, inputs.believed_base_T_cam, atol=1e-9)
    (tmp_path / "frame" / PELVIS_FILE).unlink()
    upright = gather("head", wrong_path, target=TARGET, frames=tmp_path / "frame")
    assert abs(upright.believed_base_T_cam[2, 3] - inputs.believed_base_T_cam[2, 3]) > 0.01


def test_bad_pelvis_file_is_refused(tmp_path):

    with build_rig(load_mounts(), TARGET) as rig:
        f = rig.render("head")
    write_frame(tmp_path, RgbdFrame(rgb=f.rgb, depth=f.depth, intrinsics=f.intrinsics))
    (tmp_path / PELVIS_FILE).write_text('{"roll": 0.0, "pitch": 0.0}')
    with pytest.raises(CalibrationError, match="pelvis.json: expected"):
        read_frame(tmp_path)
    (tmp_path / PELVIS_FILE).write_text('{"roll": 0.0, "pitch": 0.0, "height": -1}')
    with pytest.raises(CalibrationError, match="height > 0"):
        read_frame(tmp_path)
