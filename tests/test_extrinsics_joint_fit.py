"""Acceptance: the joint fit recovers the head mount with the mat laid off its layout, where the
single-pose fit cannot; degenerate pose sets are refused with the reason."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.fit import fit_frame, params_from_base_T_cam
from traj_vln_mj.extrinsics.joint_fit import (
    DegenerateViewsError,
    JointFitConfig,
    View,
    analyse_views,
    fit_joint,
    mount_params,
)
from traj_vln_mj.extrinsics.mount_edit import perturbed_mounts
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.extrinsics.views import (
    WAIST_POSES_29DOF,
    WAIST_POSES_YAW_ONLY,
    WaistPose,
    body_of,
    render_pose_frames,
    view_from_frame,
)
from traj_vln_mj.geometry import make_transform, rpy_to_matrix
from traj_vln_mj.robot import PinocchioCameras, load_mounts

DEG = math.pi / 180
TARGET = CalibrationTarget()
#: The mat lies 5 cm off in x and y and 5 deg off in yaw from where the layout says.
PLACEMENT = make_transform(rpy_to_matrix((0.0, 0.0, 5 * DEG)), (0.05, 0.05, 0.0))
ERROR = {"pitch": 3 * DEG, "z": 0.05, "roll": 1 * DEG, "x": 0.02, "yaw": 2 * DEG}


@pytest.fixture(scope="module")
def scene():
    true = load_mounts()
    wrong = perturbed_mounts(true, "head", **ERROR)
    rig = build_rig(true, TARGET, depth_noise=True, seed=4, base_T_layout=PLACEMENT)
    try:
        poses = WAIST_POSES_29DOF + WAIST_POSES_YAW_ONLY[3:]
        frames = render_pose_frames(rig, "head", poses, image_noise=2.0, seed=4)
        rig.set_joints(WaistPose().joints())
        stand_truth = rig.base_T_cam("head")
    finally:
        rig.close()
    pin = PinocchioCameras(mounts=wrong)
    views = [view_from_frame(f, TARGET, pin, "head") for f in frames]
    return {
        "true": true,
        "wrong": wrong,
        "frames": dict(zip(poses, frames, strict=True)),
        "views": dict(zip(poses, views, strict=True)),
        "pin": pin,
        "stand_truth": stand_truth,
    }


def _errors_mm_deg(params: np.ndarray, truth: np.ndarray) -> np.ndarray:
    d = params[:6] - truth
    return np.concatenate([1000 * d[:3], d[3:] / DEG])


def test_joint_fit_from_waist_poses_recovers_all_six_mount_parameters(scene):
    views = [scene["views"][p] for p in WAIST_POSES_29DOF]
    assert len(views) >= 5 and {p.pitch != 0 for p in WAIST_POSES_29DOF} == {True, False}
    res = fit_joint(views, scene["wrong"]["head"].parent_T_camlink)
    err = _errors_mm_deg(res.params, mount_params(scene["true"]["head"].parent_T_camlink))
    assert np.all(np.abs(err[:3]) < 5.0), err  # mm
    assert np.all(np.abs(err[3:]) < 0.2), err  # deg
    # the mat's placement is found too (it was never given to the fit)
    assert res.value("layout_x") == pytest.approx(0.05, abs=0.003)
    assert res.value("layout_y") == pytest.approx(0.05, abs=0.003)
    assert res.value("layout_yaw") == pytest.approx(5 * DEG, abs=0.2 * DEG)
    # the believed start was far off; the fit explains the pixels to a fraction of a pixel
    assert min(res.initial_view_rms_px) > 20 > 1.0 > res.rms_px
    assert res.observability.ok and res.n_poses == len(views)
    # uncertainty from the Jacobian: sub-millimetre, and the errors lie within 4 sigma
    assert np.all(res.std[:3] < 0.002) and np.all(res.std[3:6] < 0.1 * DEG)
    d = res.params[:6] - mount_params(scene["true"]["head"].parent_T_camlink)
    assert np.all(np.abs(d) < 4 * res.std[:6] + np.array([1e-3] * 3 + [0.02 * DEG] * 3))


def test_single_pose_fit_in_the_same_setup_misses_x_and_yaw(scene):
    frame = scene["frames"][WaistPose()]
    believed = scene["pin"].base_T_cam("head", body_of(frame))
    res = fit_frame(frame, believed, TARGET)
    d = params_from_base_T_cam(res.fitted_base_T_cam) - params_from_base_T_cam(scene["stand_truth"])
    # the mat's 5 cm / 5 deg placement error becomes the mount's error
    assert abs(d[0]) > 0.005 and abs(d[5]) > 0.2 * DEG
    assert abs(d[5]) == pytest.approx(5 * DEG, abs=0.5 * DEG)


def test_yaw_only_pose_set_says_it_cannot_determine_yaw_and_is_refused(scene):
    views = [scene["views"][p] for p in WAIST_POSES_YAW_ONLY]
    mount = scene["wrong"]["head"].parent_T_camlink
    obs = analyse_views(views, mount)
    assert not obs.ok and obs.rank == 8
    assert "yaw" in obs.undetermined and "layout_yaw" in obs.undetermined
    assert "pitch" not in obs.undetermined and "z" not in obs.undetermined
    with pytest.raises(DegenerateViewsError, match="cannot determine yaw"):
        fit_joint(views, mount)
    # with the measured placement as a prior (2 cm, 2 deg) the set is determined; the yaw is
    # then only as good as the prior, while roll, pitch and height stay exact
    cfg = JointFitConfig(prior_sigma_m=0.02, prior_sigma_deg=2.0)
    assert analyse_views(views, mount, cfg).ok
    res = fit_joint(views, mount, cfg)
    err = _errors_mm_deg(res.params, mount_params(scene["true"]["head"].parent_T_camlink))
    assert abs(err[2]) < 5.0 and abs(err[3]) < 0.2 and abs(err[4]) < 0.2
    assert res.sigma("yaw") > 1.0 * DEG  # the report says yaw is poorly known


def test_one_pose_and_collinear_points_are_refused_with_the_reason(scene):
    mount = scene["wrong"]["head"].parent_T_camlink
    v = scene["views"][WaistPose()]
    with pytest.raises(DegenerateViewsError, match="all 3 frames are from one waist pose"):
        fit_joint([v, v, v], mount)
    with pytest.raises(DegenerateViewsError, match="only 2 distinct waist poses"):
        fit_joint([v, scene["views"][WAIST_POSES_29DOF[1]]], mount)
    # keep only points on one line of the layout (the markers' top edges at one x)
    lines = []
    for p in WAIST_POSES_29DOF[:4]:
        w = scene["views"][p]
        x0 = np.round(w.layout_pts[:, 0], 4)
        keep = x0 == np.round(TARGET.marker_corners_base()[21][0, 0], 4)
        lines.append(
            View(
                source=w.source,
                base_T_parent=w.base_T_parent,
                uv=w.uv[keep],
                layout_pts=w.layout_pts[keep],
                labels=tuple(np.array(w.labels)[keep]),
                intrinsics=w.intrinsics,
            )
        )
    with pytest.raises(DegenerateViewsError, match="lie on a line"):
        fit_joint(lines, mount, JointFitConfig(min_points_per_view=2))


def test_optional_depth_scale_is_estimated_from_the_depth_at_the_markers(scene):
    import dataclasses

    from traj_vln_mj.extrinsics.views import marker_depths

    views = []
    for p in WAIST_POSES_29DOF:
        v, f = scene["views"][p], scene["frames"][p]
        scaled = dataclasses.replace(f, depth=f.depth * np.float32(1.03))  # a 3 % scale error
        from traj_vln_mj.extrinsics.detect import detect_target

        pts, d, std, _ = marker_depths(scaled, detect_target(scaled, TARGET), TARGET)
        assert len(d) >= 4
        views.append(dataclasses.replace(v, depth_pts=pts, depth_m=d, depth_std_m=std))
    mount = scene["wrong"]["head"].parent_T_camlink
    res = fit_joint(views, mount, JointFitConfig(depth_scale=True))
    assert res.names[-1] == "depth_scale"
    assert res.depth_scale == pytest.approx(1.03, abs=0.005)
    assert abs(res.depth_scale - 1.03) < 4 * res.sigma("depth_scale") + 1e-3
    # the mount is unchanged by the extra parameter
    err = _errors_mm_deg(res.params, mount_params(scene["true"]["head"].parent_T_camlink))
    assert np.all(np.abs(err[:3]) < 5.0) and np.all(np.abs(err[3:]) < 0.2)


def test_why_yaw_only_is_degenerate_rotating_mount_and_mat_about_the_waist_axis():
    """The null direction the rank analysis finds, checked geometrically: turn the mat about the
    waist-yaw axis by G and the mount by inv(B0) G B0 (B0, B1: the parent body at waist yaw 0 and
    +18 deg, G = B1 inv(B0) a rotation about that axis): no pixel of a yaw-only view moves; a
    waist-pitch view moves by pixels."""
    from traj_vln_mj.extrinsics.report import predicted
    from traj_vln_mj.geometry import invert_transform

    mounts = load_mounts()
    pin = PinocchioCameras(mounts=mounts)
    mount = mounts["head"]

    def parent(pose: WaistPose) -> np.ndarray:
        return pin.base_T_cam("head", pose.joints()) @ invert_transform(mount.parent_T_cam)

    B0, B1 = parent(WaistPose()), parent(WaistPose(yaw=18 * DEG))
    G = B1 @ invert_transform(B0)
    M, M2 = mount.parent_T_camlink, invert_transform(B0) @ G @ B0 @ mount.parent_T_camlink
    pts = np.concatenate(list(TARGET.marker_corners_base().values()))
    for pose, moves in ((WaistPose(yaw=-9 * DEG), False), (WaistPose(pitch=10 * DEG), True)):
        v = View(
            source="",
            base_T_parent=parent(pose),
            uv=np.zeros((len(pts), 2)),
            layout_pts=pts,
            labels=(),
            intrinsics=mount.intrinsics,
        )
        shift = np.abs(predicted(v, M2, [G]) - predicted(v, M, [np.eye(4)]))
        assert (shift.max() > 1.0) if moves else (shift.max() < 1e-6)
