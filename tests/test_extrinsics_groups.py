"""A target of several pieces laid independently (their relative placement unknown): the layout
says which markers are on which piece, and the joint fit estimates each piece's placement."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.joint_fit import JointFitConfig, View, fit_joint, mount_params
from traj_vln_mj.extrinsics.mount_edit import perturbed_mounts
from traj_vln_mj.extrinsics.target import MarkerGroup, compact_target, load_target, target_toml
from traj_vln_mj.extrinsics.views import WAIST_POSES_29DOF, render_pose_frames, view_from_frame
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    invert_transform,
    make_transform,
    project_points,
    rpy_to_matrix,
    transform_points,
)
from traj_vln_mj.robot import PinocchioCameras, load_mounts

DEG = math.pi / 180
GROUPS = (
    MarkerGroup(name="right", markers=(20, 23, 25)),
    MarkerGroup(name="middle", markers=(21, 26), board=True),
    MarkerGroup(name="left", markers=(22, 24, 27)),
)
TARGET = dataclasses.replace(compact_target(), groups=GROUPS)


def _floor(x: float, y: float, yaw_deg: float) -> np.ndarray:
    return make_transform(rpy_to_matrix((0.0, 0.0, yaw_deg * DEG)), (x, y, 0.0))


def test_layout_with_groups_round_trips_and_bad_groups_are_refused(tmp_path):
    path = tmp_path / "layout.toml"
    path.write_text(target_toml(TARGET))
    assert load_target(path) == TARGET
    assert TARGET.group_names == ("right", "middle", "left")
    assert TARGET.group_of("marker24.tl") == 2 and TARGET.group_of("board.3") == 1
    with pytest.raises(ConfigError, match="exactly one target group"):
        dataclasses.replace(TARGET, groups=GROUPS[:2])
    with pytest.raises(ConfigError, match="board must be in exactly one"):
        dataclasses.replace(
            TARGET, groups=(*GROUPS[:1], dataclasses.replace(GROUPS[1], board=False), GROUPS[2])
        )


def test_each_piece_placed_differently_is_found_with_the_mount():
    """Exact projections (plus 0.3 px noise) of three pieces each laid off the layout
    differently: the fit finds all three placements and the mount."""
    shipped = load_mounts()
    mount0 = shipped["head"]
    true_mount = perturbed_mounts(shipped, "head", pitch=3 * DEG, z=0.05, x=0.02, yaw=2 * DEG)
    M = true_mount["head"].parent_T_camlink
    truth = [_floor(0.03, 0.02, 2.0), _floor(-0.02, 0.04, -3.0), _floor(0.05, -0.03, 4.0)]
    pin = PinocchioCameras(mounts=shipped)
    corners = TARGET.marker_corners_base()
    ids = sorted(corners)
    pts = np.concatenate([corners[i] for i in ids] + [TARGET.board_corners_base()])
    labels = [f"marker{i}.{c}" for i in ids for c in "abcd"]
    labels += [f"board.{j}" for j in range(len(TARGET.board_corners_base()))]
    groups = np.array([TARGET.group_of(lb) for lb in labels])
    rng = np.random.default_rng(0)
    k = mount0.intrinsics
    views = []
    for pose in WAIST_POSES_29DOF:
        B = pin.base_T_cam("head", pose.joints()) @ invert_transform(mount0.parent_T_cam)
        base = np.empty_like(pts)
        for g, L in enumerate(truth):
            base[groups == g] = transform_points(L, pts[groups == g])
        uv, z = project_points(transform_points(invert_transform(B @ M @ CAMLINK_T_CAM), base), k)
        ok = (
            (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < k.width) & (uv[:, 1] > 0) & (uv[:, 1] < k.height)
        )
        views.append(
            View(
                source=pose.label(),
                base_T_parent=B,
                uv=uv[ok] + rng.normal(0, 0.3, (int(ok.sum()), 2)),
                layout_pts=pts[ok],
                labels=tuple(np.array(labels)[ok]),
                intrinsics=k,
                groups=groups[ok],
            )
        )
    cfg = JointFitConfig(groups=TARGET.group_names)
    res = fit_joint(views, mount0.parent_T_camlink, cfg)
    assert res.names[6:9] == ("right_x", "right_y", "right_yaw") and len(res.names) == 15
    d = res.params[:6] - mount_params(M)
    assert np.all(np.abs(d[:3]) < 0.002) and np.all(np.abs(d[3:]) < 0.1 * DEG)
    assert np.all(np.abs(d) < 4 * res.std[:6])  # and within the reported uncertainty
    for got, want in zip(res.base_T_groups, truth, strict=True):
        assert got[:2, 3] == pytest.approx(want[:2, 3], abs=0.002)
        assert math.atan2(got[1, 0], got[0, 0]) == pytest.approx(
            math.atan2(want[1, 0], want[0, 0]), abs=0.1 * DEG
        )


def test_rendered_mat_fit_as_three_pieces_recovers_the_mount():
    true = load_mounts()
    wrong = perturbed_mounts(true, "head", pitch=3 * DEG, z=0.05, roll=1 * DEG, yaw=2 * DEG)
    offset = _floor(0.04, 0.03, 3.0)
    rig = build_rig(true, TARGET, depth_noise=True, seed=2, base_T_layout=offset)
    try:
        frames = render_pose_frames(rig, "head", WAIST_POSES_29DOF, image_noise=1.0, seed=2)
    finally:
        rig.close()
    pin = PinocchioCameras(mounts=wrong)
    views = [view_from_frame(f, TARGET, pin, "head") for f in frames]
    assert views[0].groups is not None and set(views[0].groups) == {0, 1, 2}
    res = fit_joint(
        views, wrong["head"].parent_T_camlink, JointFitConfig(groups=TARGET.group_names)
    )
    d = res.params[:6] - mount_params(true["head"].parent_T_camlink)
    assert np.all(np.abs(d[:3]) < 0.005) and np.all(np.abs(d[3:]) < 0.2 * DEG)
    for got in res.base_T_groups:  # the whole mat was laid as one: every piece is found there
        assert got[:2, 3] == pytest.approx([0.04, 0.03], abs=0.003)
