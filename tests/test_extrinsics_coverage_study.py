"""Uncertainty coverage of the joint fit: the report's 95 % intervals contain the truth.

The rendered study (100 seeded runs, several minutes on 2 cores) is marked ``study`` and left out
of the default selection (pyproject's addopts deselect it); run it with
``python -m pytest -q -m study tests/test_extrinsics_coverage_study.py -s``. It prints each
parameter's coverage with and without the bias floor. The synthetic check (exact projections plus
Gaussian pixel noise, no rendering) runs in the default selection.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.joint_fit import (
    View,
    fit_joint,
    mount_from_params,
    mount_params,
)
from traj_vln_mj.extrinsics.report import ci95
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.extrinsics.views import WAIST_POSES_29DOF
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
NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "layout_x", "layout_y", "layout_yaw")


def _random_error(rng) -> dict[str, float]:
    return {
        "x": rng.uniform(-0.02, 0.02),
        "y": rng.uniform(-0.02, 0.02),
        "z": rng.uniform(-0.05, 0.05),
        "roll": rng.uniform(-1, 1) * DEG,
        "pitch": rng.uniform(-3, 3) * DEG,
        "yaw": rng.uniform(-2, 2) * DEG,
    }


def _random_placement(rng) -> np.ndarray:
    yaw = rng.uniform(-5, 5) * DEG
    return make_transform(
        rpy_to_matrix((0.0, 0.0, yaw)), (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0)
    )


def _truth(true_mount: np.ndarray, placement: np.ndarray) -> np.ndarray:
    yaw = math.atan2(placement[1, 0], placement[0, 0])
    return np.concatenate([mount_params(true_mount), [placement[0, 3], placement[1, 3], yaw]])


def _inside(res, truth: np.ndarray, floor: bool) -> np.ndarray:
    d = res.params - truth
    half = np.array(
        [
            ci95(n, s) * (1e-3 if n in ("x", "y", "z", "layout_x", "layout_y") else DEG)
            if floor
            else 1.96 * s
            for n, s in zip(res.names, res.std, strict=True)
        ]
    )
    return np.abs(d) <= half


def test_synthetic_intervals_cover_the_truth_at_their_nominal_rate():
    """Exact pinhole projections of the mat's corners from the 7 waist poses plus 0.3 px
    Gaussian noise: the Jacobian's 95 % intervals (no floor) contain the truth ~95 % of runs."""
    target = CalibrationTarget()
    shipped = load_mounts()
    pin = PinocchioCameras(mounts=shipped)
    mount0 = shipped["head"]
    k = mount0.intrinsics
    base_T_parents = []
    for pose in WAIST_POSES_29DOF:
        base_T_cam = pin.base_T_cam("head", pose.joints())
        base_T_parents.append(base_T_cam @ invert_transform(mount0.parent_T_cam))
    pts = np.concatenate(list(target.marker_corners_base().values()))
    runs, hits = 60, np.zeros(len(NAMES))
    for run in range(runs):
        rng = np.random.default_rng(run)
        err = _random_error(rng)
        true_mount = mount_from_params(
            mount_params(mount0.parent_T_camlink)
            + np.array([err[n] for n in ("x", "y", "z", "roll", "pitch", "yaw")])
        )
        placement = _random_placement(rng)
        views = []
        for i, B in enumerate(base_T_parents):
            cam_T_layout = invert_transform(B @ true_mount @ CAMLINK_T_CAM) @ placement
            uv, z = project_points(transform_points(cam_T_layout, pts), k)
            ok = (z > 0) & (uv[:, 0] > 0) & (uv[:, 0] < k.width) & (uv[:, 1] > 0)
            ok &= uv[:, 1] < k.height
            uv = uv[ok] + rng.normal(0.0, 0.3, (int(ok.sum()), 2))
            views.append(
                View(
                    source=f"synthetic {i}",
                    base_T_parent=B,
                    uv=uv,
                    layout_pts=pts[ok],
                    labels=tuple(str(j) for j in range(int(ok.sum()))),
                    intrinsics=k,
                )
            )
        res = fit_joint(views, mount0.parent_T_camlink)
        assert res.sigma_px == pytest.approx(0.3, rel=0.2)
        hits += _inside(res, _truth(true_mount, placement), floor=False)
    coverage = hits / runs
    assert np.all(coverage >= 0.85), dict(zip(NAMES, coverage, strict=True))
    assert np.all(coverage <= 1.0)


@pytest.mark.study
def test_rendered_intervals_cover_the_truth_in_90_of_100_runs():
    """100 seeded renders varying the image noise (0.5-3 grey levels), the mount error (up to
    2 cm x / y, 5 cm height, 1 / 3 / 2 deg roll / pitch / yaw) and the mat's placement (up to
    5 cm, 5 deg), with D435 depth noise: the report's intervals (1.96 sigma + bias floor)
    contain the truth in at least 90 runs for every parameter."""
    from traj_vln_mj.extrinsics.calibration_scene import build_rig
    from traj_vln_mj.extrinsics.mount_edit import perturbed_mounts
    from traj_vln_mj.extrinsics.views import render_pose_frames, view_from_frame

    target = CalibrationTarget()
    shipped = load_mounts()
    pin = PinocchioCameras(mounts=shipped)
    runs = 100
    hits, hits_raw = np.zeros(len(NAMES)), np.zeros(len(NAMES))
    errors = []
    for run in range(runs):
        rng = np.random.default_rng(1000 + run)
        true = perturbed_mounts(shipped, "head", **_random_error(rng))
        placement = _random_placement(rng)
        rig = build_rig(true, target, depth_noise=True, seed=run, base_T_layout=placement)
        try:
            noise = rng.uniform(0.5, 3.0)
            frames = render_pose_frames(rig, "head", WAIST_POSES_29DOF, image_noise=noise, seed=run)
        finally:
            rig.close()
        views = [view_from_frame(f, target, pin, "head") for f in frames]
        res = fit_joint(views, shipped["head"].parent_T_camlink)
        truth = _truth(true["head"].parent_T_camlink, placement)
        hits += _inside(res, truth, floor=True)
        hits_raw += _inside(res, truth, floor=False)
        errors.append(res.params - truth)
    e = np.array(errors)
    scale = np.array([1000, 1000, 1000, 1 / DEG, 1 / DEG, 1 / DEG, 1000, 1000, 1 / DEG])
    for i, n in enumerate(NAMES):
        print(
            f"{n}: coverage {hits[i]:.0f}/{runs} (without floor {hits_raw[i]:.0f}); error mean "
            f"{np.mean(e[:, i]) * scale[i]:+.3f} max {np.max(np.abs(e[:, i])) * scale[i]:.3f} "
            f"({'mm' if scale[i] == 1000 else 'deg'})"
        )
    assert np.all(hits >= 90), dict(zip(NAMES, hits, strict=True))
    # the acceptance tolerance holds in every run
    assert np.all(np.abs(e[:, :3]) < 0.005) and np.all(np.abs(e[:, 3:6]) < 0.2 * DEG)
