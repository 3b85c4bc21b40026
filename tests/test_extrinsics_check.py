"""check: a wrong mount gives large marker errors, the right one passes; K and FK agreement."""

from __future__ import annotations

import math

from traj_vln_mj.extrinsics.__main__ import main
from traj_vln_mj.extrinsics.check import check_intrinsics, mujoco_vs_pinocchio
from traj_vln_mj.extrinsics.commands import gather, run_check
from traj_vln_mj.extrinsics.mount_edit import mounts_toml, perturbed_mounts
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH, load_mounts

TARGET = CalibrationTarget()


def test_check_passes_the_right_mount(tmp_path):
    res = run_check(
        gather("head", DEFAULT_MOUNTS_PATH, target=TARGET), TARGET, out=tmp_path / "out"
    )
    assert res.ok, res.problems
    assert res.n_markers >= 10 and res.n_board_corners >= 6
    assert res.max_error_m < 0.01
    assert res.reprojection_rms_px < 1.0
    assert res.agreement["mujoco_vs_pinocchio"]["translation_mm"] < 1e-3
    assert res.agreement["mujoco_vs_pinocchio"]["rotation_deg"] < 1e-4
    assert res.intrinsics.ok
    assert {p.name for p in (tmp_path / "out").iterdir()} == {
        "check.json",
        "check.md",
        "check_overlay.png",
    }


def test_check_detects_a_wrong_mount(tmp_path):
    wrong = perturbed_mounts(load_mounts(), "head", pitch=math.radians(2), y=0.03)
    path = tmp_path / "wrong.toml"
    path.write_text(mounts_toml(wrong))
    res = run_check(gather("head", path, target=TARGET), TARGET)
    assert not res.ok
    assert res.max_error_m > 0.05
    assert "marker errors" in res.problems[0]
    assert main(["check", "--mounts", str(path)]) == 1


def test_check_flags_intrinsics_that_disagree_with_the_fov(tmp_path):
    wrong = perturbed_mounts(load_mounts(), "head", fx=40.0, fy=40.0)
    path = tmp_path / "wrong_k.toml"
    path.write_text(mounts_toml(wrong))
    res = run_check(gather("head", path, target=TARGET), TARGET, expected_fov_deg=(55.1, 42.7))
    assert not res.intrinsics.ok
    assert any("focal lengths differ" in p for p in res.problems)
    assert any("field of view" in p for p in res.problems)


def test_check_intrinsics_pure():
    k = Intrinsics.from_fovy(42.7, 640, 480)
    assert check_intrinsics(k, k, expected_fov_deg=(k.fovx_deg, 42.7)).ok
    off = Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx + 12, cy=k.cy, width=640, height=480)
    assert "principal point" in check_intrinsics(off, k).problems[0]


def test_mujoco_and_pinocchio_agree_with_waist_bent():
    d = mujoco_vs_pinocchio(
        load_mounts(), "head", joints={"waist_pitch_joint": 0.3, "waist_yaw_joint": -0.2}
    )
    assert d["mujoco_vs_pinocchio"]["translation_mm"] < 1e-3
    assert d["mujoco_vs_mount_formula"]["rotation_deg"] < 1e-4
