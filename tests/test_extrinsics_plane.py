"""geometry.fit_plane_ransac / fit_plane_lsq / rotation_angle (pure)."""

from __future__ import annotations

import math

import numpy as np

from traj_vln_mj.extrinsics.fit import roll_pitch_from_floor_normal
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    fit_plane_lsq,
    fit_plane_ransac,
    rot_x,
    rotation_angle,
    rpy_to_matrix,
)


def test_ransac_ignores_outliers_and_orients_the_normal():
    rng = np.random.default_rng(1)
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), np.full(3000, -1.25)]
    floor[:, 2] += rng.normal(0, 0.002, 3000)
    clutter = rng.uniform(-2, 2, (1500, 3))
    pts = np.vstack([floor, clutter, [[np.nan, 0, 0]]])
    plane = fit_plane_ransac(pts, 0.01, rng=rng)
    assert plane is not None
    assert rotation_angle(np.eye(3)) == 0.0
    assert math.degrees(math.acos(plane.normal @ [0, 0, 1])) < 0.2
    assert abs(plane.offset - 1.25) < 0.002
    assert plane.inliers[:3000].mean() > 0.95 and not plane.inliers[-1]


def test_prior_rejects_a_wall():
    rng = np.random.default_rng(2)
    wall = np.c_[np.full(2000, 1.5), rng.uniform(-1, 1, (2000, 2))]
    assert fit_plane_ransac(wall, 0.01, normal_prior=[0, 0, 1], max_angle=0.3, rng=rng) is None
    n, d = fit_plane_lsq(wall)
    assert abs(abs(n[0]) - 1) < 1e-9 and abs(d - 1.5) < 1e-9


def test_roll_pitch_from_normal_inverts_rpy():
    for roll, pitch in ((0.0, 0.83), (0.02, 0.9), (-0.05, 0.3)):
        base_R_cam = rpy_to_matrix((roll, pitch, 0.4)) @ CAMLINK_T_CAM[:3, :3]
        up_cam = base_R_cam.T @ [0, 0, 1]
        r, p = roll_pitch_from_floor_normal(up_cam)
        assert abs(r - roll) < 1e-12 and abs(p - pitch) < 1e-12
    assert abs(rotation_angle(rot_x(0.3), np.eye(3)) - 0.3) < 1e-12
