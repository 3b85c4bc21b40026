"""Acceptance: fit recovers a deliberately wrong head mount from rendered (and recorded) frames."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.commands import gather, run_fit
from traj_vln_mj.extrinsics.fit import fit_frame, params_from_base_T_cam
from traj_vln_mj.extrinsics.frames_io import read_frame, write_frame
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.robot import load_mounts

DEG = math.pi / 180
TARGET = CalibrationTarget()


@pytest.fixture(scope="module")
def wrong_path(tmp_path_factory):
    wrong = perturbed_mounts(load_mounts(), "head", pitch=3 * DEG, z=0.05, roll=1 * DEG)
    path = tmp_path_factory.mktemp("mounts") / "wrong.toml"
    path.write_text(mounts_toml(wrong, "pitch +3 deg, height +5 cm, roll +1 deg"))
    return path


@pytest.fixture(scope="module")
def inputs(wrong_path):
    return gather("head", wrong_path, target=TARGET)


def _errors(fitted, truth):
    d = params_from_base_T_cam(fitted) - params_from_base_T_cam(truth)
    return abs(d[2]), abs(d[3]) / DEG, abs(d[4]) / DEG  # height m, roll deg, pitch deg


def test_fit_recovers_height_pitch_roll_and_reports_before_after(inputs, tmp_path):
    rep = run_fit(inputs, TARGET, tmp_path / "out")
    e = rep["after"]["error_vs_truth"]
    assert abs(e["height_mm"]) < 5.0
    assert abs(e["pitch_deg"]) < 0.2 and abs(e["roll_deg"]) < 0.2
    b = rep["before"]["error_vs_truth"]
    assert b["height_mm"] == pytest.approx(50.0, abs=0.5)
    assert b["pitch_deg"] == pytest.approx(3.0, abs=0.01)
    assert rep["before"]["max_marker_error_mm"] > 50 > 10 > rep["after"]["max_marker_error_mm"]
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == [
        "mounts.toml",
        "overlay_after.png",
        "overlay_before.png",
        "report.json",
        "report.md",
    ]
    md = (tmp_path / "out" / "report.md").read_text()
    assert "before (believed)" in md and "after (fitted)" in md
    # the written mounts load, and put the camera where the truth is
    fitted = load_mounts(tmp_path / "out" / "mounts.toml")
    true = load_mounts()
    np.testing.assert_allclose(
        fitted["head"].parent_T_camlink, true["head"].parent_T_camlink, atol=2e-3
    )
    assert json.loads((tmp_path / "out" / "report.json").read_text())["mode"] == "6dof"


def test_fit_from_recorded_16bit_mm_frames(inputs, tmp_path):
    write_frame(tmp_path / "frame", inputs.frame)
    frame = read_frame(tmp_path / "frame")
    assert frame.joints == pytest.approx(inputs.joints)
    res = fit_frame(frame, inputs.believed_base_T_cam, TARGET)
    dh, dr, dp = _errors(res.fitted_base_T_cam, inputs.true_base_T_cam)
    assert dh < 0.005 and dr < 0.2 and dp < 0.2


def test_plane_mode_keeps_x_y_yaw(inputs):
    res = fit_frame(inputs.frame, inputs.believed_base_T_cam, TARGET, mode="plane")
    assert res.mode == "plane"
    dh, dr, dp = _errors(res.fitted_base_T_cam, inputs.true_base_T_cam)
    assert dh < 0.005 and dr < 0.2 and dp < 0.2
    before = params_from_base_T_cam(inputs.believed_base_T_cam)
    after = params_from_base_T_cam(res.fitted_base_T_cam)
    np.testing.assert_allclose(after[[0, 1, 5]], before[[0, 1, 5]], atol=1e-9)


def test_fit_with_depth_noise_and_xy_yaw_error(tmp_path):
    wrong = perturbed_mounts(
        load_mounts(), "head", pitch=-2 * DEG, z=-0.03, x=0.03, y=-0.02, yaw=2 * DEG
    )
    path = tmp_path / "wrong.toml"
    path.write_text(mounts_toml(wrong))
    inp = gather("head", path, target=TARGET, depth_noise=True, seed=3)
    res = fit_frame(inp.frame, inp.believed_base_T_cam, TARGET)
    d = params_from_base_T_cam(res.fitted_base_T_cam) - params_from_base_T_cam(inp.true_base_T_cam)
    assert np.all(np.abs(d[:3]) < 0.005)
    assert np.all(np.abs(d[3:]) < 0.2 * DEG)
