"""Bad calibration input: a specific error and no output file."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from traj_vln_mj.errors import CalibrationError, ConfigError
from traj_vln_mj.extrinsics.__main__ import main
from traj_vln_mj.extrinsics.check import check_frame
from traj_vln_mj.extrinsics.commands import gather, run_fit
from traj_vln_mj.extrinsics.frames_io import (
    RgbdFrame,
    parse_intrinsics_json,
    read_frame,
    write_frame,
)
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH

TARGET = CalibrationTarget()


@pytest.fixture(scope="module")
def inputs():
    return gather("head", DEFAULT_MOUNTS_PATH, target=TARGET)


def _no_output(out):
    assert not out.exists() or not any(out.iterdir())


def test_no_floor_visible(inputs, tmp_path):
    h, w = inputs.frame.depth.shape
    # a wall 1.5 m straight in front of the camera: every pixel at the same z-depth
    wall = dataclasses.replace(
        inputs.frame, depth=np.full((h, w), 1.5, np.float32), rgb=np.full((h, w, 3), 200, np.uint8)
    )
    bad = dataclasses.replace(inputs, frame=wall)
    with pytest.raises(CalibrationError, match="no floor visible"):
        run_fit(bad, TARGET, tmp_path / "out")
    _no_output(tmp_path / "out")


def test_too_few_markers(inputs, tmp_path):
    blank = dataclasses.replace(inputs.frame, rgb=np.full_like(inputs.frame.rgb, 128))
    bad = dataclasses.replace(inputs, frame=blank)
    with pytest.raises(CalibrationError, match="too few markers"):
        run_fit(bad, TARGET, tmp_path / "out", mode="6dof")
    _no_output(tmp_path / "out")
    mount = inputs.mounts["head"]
    with pytest.raises(CalibrationError, match="floor markers detected"):
        check_frame(blank, mount, inputs.believed_base_T_cam, TARGET)


@pytest.mark.parametrize("value", [0.0, np.nan])
def test_depth_all_zero_or_nan(inputs, tmp_path, value):
    d = np.full_like(inputs.frame.depth, value)
    bad = dataclasses.replace(inputs, frame=dataclasses.replace(inputs.frame, depth=d))
    with pytest.raises(CalibrationError, match="no valid pixel"):
        run_fit(bad, TARGET, tmp_path / "out")
    _no_output(tmp_path / "out")


def test_recorded_zero_depth_png(inputs, tmp_path):
    write_frame(tmp_path / "f", inputs.frame)
    cv2.imwrite(str(tmp_path / "f" / "depth.png"), np.zeros((480, 640), np.uint16))
    with pytest.raises(CalibrationError, match="all zero or NaN"):
        read_frame(tmp_path / "f")
    rc = main(["fit", "--frames", str(tmp_path / "f"), "--out", str(tmp_path / "out")])
    assert rc == 2
    _no_output(tmp_path / "out")


def test_image_and_depth_sizes_differ(inputs, tmp_path):
    write_frame(tmp_path / "f", inputs.frame)
    cv2.imwrite(str(tmp_path / "f" / "depth.png"), np.full((240, 320), 1500, np.uint16))
    with pytest.raises(CalibrationError, match="640x480 but depth is 320x240"):
        read_frame(tmp_path / "f")
    frame = RgbdFrame(
        rgb=inputs.frame.rgb, depth=inputs.frame.depth[:240], intrinsics=inputs.frame.intrinsics
    )
    bad = dataclasses.replace(inputs, frame=frame)
    with pytest.raises(CalibrationError, match="depth is 640x240"):
        run_fit(bad, TARGET, tmp_path / "out")
    _no_output(tmp_path / "out")


def test_intrinsics_json_missing_fields(inputs, tmp_path):
    with pytest.raises(CalibrationError, match="missing field.*ppx, ppy"):
        parse_intrinsics_json({"width": 640, "height": 480, "fx": 600.0, "fy": 600.0})
    write_frame(tmp_path / "f", inputs.frame)
    (tmp_path / "f" / "intrinsics.json").write_text(json.dumps({"width": 640, "fx": 613.8}))
    with pytest.raises(CalibrationError, match="missing field.*height"):
        read_frame(tmp_path / "f")
    assert main(["check", "--frames", str(tmp_path / "f"), "--out", str(tmp_path / "o")]) == 2
    _no_output(tmp_path / "o")


def test_intrinsics_json_open3d_format():
    k, model, coeffs, scale = parse_intrinsics_json(
        {
            "width": 640,
            "height": 480,
            "depth_scale": 1000.0,
            "intrinsic_matrix": [613.8, 0, 0, 0, 613.9, 0, 317.1, 248.8, 1],
        }
    )
    assert (k.fx, k.fy, k.cx, k.cy) == (613.8, 613.9, 317.1, 248.8)
    assert scale == pytest.approx(0.001) and model == "none" and not any(coeffs)


def test_mount_naming_a_body_the_robot_lacks(tmp_path):
    text = DEFAULT_MOUNTS_PATH.read_text().replace(
        'parent = "torso_link"', 'parent = "head_link"', 1
    )
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="unknown body 'head_link'.*torso_link"):
        gather("head", path, target=TARGET)
    assert main(["fit", "--mounts", str(path), "--out", str(tmp_path / "out")]) == 2
    _no_output(tmp_path / "out")
