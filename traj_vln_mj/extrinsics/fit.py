"""``fit``: estimate a camera's mount from RGB-D frames of the floor (and the calibration mat).

1. Floor plane (3 DoF, needs only a visible floor): every ``stride``-th valid depth pixel is
   deprojected into the optical frame and a robust plane fitted
   (:func:`traj_vln_mj.geometry.fit_plane_ransac`, hypotheses restricted to within
   ``max_prior_angle`` of the floor normal the believed mount predicts, inlier tolerance from the
   D435 stereo noise model). The plane normal gives the camera's roll and pitch, its distance the
   camera height above the floor. x, y and yaw are unobservable from a plane and are kept.
2. Board / markers (6 DoF, with the calibration mat in view): ``cv2.solvePnP`` on every detected
   marker and ChArUco corner with its known base position gives the full pose; the final pose keeps
   height, roll and pitch from the dense floor plane (sub-millimetre in simulation, insensitive to
   a depth scale error in roll and pitch) and solves x, y and yaw by least-squares reprojection
   with those fixed. The PnP-only pose is reported too, as a consistency check.

The camera pose is parameterised as the mounts are written: ``base_T_camlink = [Rz(yaw) Ry(pitch)
Rx(roll) | (x, y, z)]`` (URDF rpy of the camera body frame in the base frame; z = height above the
floor). The updated mount is ``parent_T_camlink = inv(base_T_parent) @ base_T_camlink`` with
``base_T_parent`` from the robot's forward kinematics of the frame's joint state.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.extrinsics.detect import Detections, correspondences, detect_target
from traj_vln_mj.extrinsics.frames_io import RgbdFrame, undistort_pixels, validate_frame
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    Intrinsics,
    Plane,
    fit_plane_ransac,
    invert_transform,
    make_transform,
    matrix_to_rpy,
    pixel_rays,
    project_points,
    rpy_to_matrix,
    transform_points,
)
from traj_vln_mj.sensors import DepthNoise

#: Focal length (pixels) of the D435 depth imager at 640x480, for the noise model.
D435_DEPTH_F_PX = 382.6
MODES = ("auto", "plane", "6dof")


# --- pose parameterisation -----------------------------------------------------------------------


def base_T_cam_from_params(params: np.ndarray) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) (m, rad) of ``base_T_camlink`` -> 4x4 ``base_T_cam``."""
    x, y, z, r, p, yw = (float(v) for v in params)
    return make_transform(rpy_to_matrix((r, p, yw)), (x, y, z)) @ CAMLINK_T_CAM


def params_from_base_T_cam(base_T_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`base_T_cam_from_params`."""
    base_T_camlink = base_T_cam @ invert_transform(CAMLINK_T_CAM)
    return np.concatenate([base_T_camlink[:3, 3], matrix_to_rpy(base_T_camlink[:3, :3])])


def roll_pitch_from_floor_normal(normal_cam: np.ndarray) -> tuple[float, float]:
    """URDF (roll, pitch) (rad) of the camera body frame from the floor's up normal expressed in
    the optical frame. The third row of ``Rz Ry Rx`` is ``(-sin p, cos p sin r, cos p cos r)`` =
    the up vector in camlink coordinates; yaw does not enter."""
    n = CAMLINK_T_CAM[:3, :3] @ (np.asarray(normal_cam, float) / np.linalg.norm(normal_cam))
    pitch = math.asin(max(-1.0, min(1.0, -n[0])))
    roll = math.atan2(n[1], n[2])
    return roll, pitch


# --- the floor plane -----------------------------------------------------------------------------


@dataclass(frozen=True)
class FloorFit:
    """Floor plane in the optical frame and the camera height / roll / pitch it implies."""

    normal_cam: np.ndarray
    height_m: float
    roll_rad: float
    pitch_rad: float
    n_points: int
    n_inliers: int
    rms_m: float
    plane: Plane


def floor_points_cam(
    frame: RgbdFrame, stride: int = 4, depth_range: tuple[float, float] = (0.1, 10.0)
) -> np.ndarray:
    """(N, 3) optical-frame points (metres) of every ``stride``-th pixel with valid depth."""
    h, w = frame.depth.shape
    rows, cols = np.mgrid[0:h:stride, 0:w:stride]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    d = frame.depth[rows.ravel(), cols.ravel()].astype(np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d >= depth_range[0]) & (d <= depth_range[1])
    uv, d = uv[ok], d[ok]
    uv = undistort_pixels(frame, uv)
    return pixel_rays(uv, frame.intrinsics) * d[:, None]


def fit_floor(
    frame: RgbdFrame,
    prior_base_T_cam: np.ndarray,
    *,
    stride: int = 4,
    max_prior_angle_deg: float = 15.0,
    max_height_change_m: float = 0.5,
    min_inlier_fraction: float = 0.2,
    min_inliers: int = 500,
    noise: DepthNoise | None = None,
    noise_f_px: float = D435_DEPTH_F_PX,
    base_tolerance_m: float = 0.005,
    depth_range: tuple[float, float] = (0.1, 10.0),
    surface_height_m: float = 0.0,
    seed: int = 0,
) -> FloorFit:
    """Robust floor plane fit; raises :class:`CalibrationError` if no floor is visible.

    ``prior_base_T_cam``: the believed pose; plane hypotheses must lie within
    ``max_prior_angle_deg`` of its floor normal and ``max_height_change_m`` of its height.
    Inlier tolerance per point: ``base_tolerance_m + 3 * std(z)`` of the stereo noise model.
    ``surface_height_m``: height of the seen surface above the floor (a calibration mat's
    thickness), added to the plane distance to give the camera height above the floor.
    """
    validate_frame(frame)
    pts = floor_points_cam(frame, stride, depth_range)
    if len(pts) < min_inliers:
        raise CalibrationError(
            f"{frame.source}: only {len(pts)} depth samples in range {depth_range} m (need "
            f"{min_inliers}); is the depth stream valid and the floor in view?"
        )
    noise = noise or DepthNoise()
    tol = base_tolerance_m + 3.0 * noise.std(pts[:, 2], noise_f_px)
    prior_normal = prior_base_T_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    h0 = float(prior_base_T_cam[2, 3]) - surface_height_m
    plane = fit_plane_ransac(
        pts,
        tol,
        normal_prior=prior_normal,
        max_angle=math.radians(max_prior_angle_deg),
        offset_range=(max(h0 - max_height_change_m, 0.0), h0 + max_height_change_m),
        rng=np.random.default_rng(seed),
    )
    n_in = int(plane.inliers.sum()) if plane is not None else 0
    if plane is None or n_in < max(min_inliers, min_inlier_fraction * len(pts)):
        raise CalibrationError(
            f"{frame.source}: no floor visible: no plane within {max_prior_angle_deg:.0f} deg "
            f"of the believed floor normal and {max_height_change_m:.2f} m of the believed "
            f"height {h0:.2f} m covers {100 * min_inlier_fraction:.0f}% of the "
            f"{len(pts)} depth samples (best: {n_in}); point the camera at open, flat floor"
        )
    roll, pitch = roll_pitch_from_floor_normal(plane.normal)
    return FloorFit(
        normal_cam=plane.normal,
        height_m=float(plane.offset) + surface_height_m,
        roll_rad=roll,
        pitch_rad=pitch,
        n_points=len(pts),
        n_inliers=n_in,
        rms_m=plane.rms,
        plane=plane,
    )


def pose_with_floor(prior_base_T_cam: np.ndarray, floor: FloorFit) -> np.ndarray:
    """``base_T_cam`` with height, roll and pitch from the floor fit; x, y, yaw of the prior."""
    p = params_from_base_T_cam(prior_base_T_cam)
    p[2], p[3], p[4] = floor.height_m, floor.roll_rad, floor.pitch_rad
    return base_T_cam_from_params(p)


# --- 6 DoF from the target -----------------------------------------------------------------------


@dataclass(frozen=True)
class TargetFit:
    """Pose from the detected target: PnP alone, and with height/roll/pitch from the floor."""

    pnp_base_T_cam: np.ndarray
    fused_base_T_cam: np.ndarray | None
    n_points: int
    pnp_rms_px: float
    fused_rms_px: float | None


def _reproj_residual(
    base_T_cam: np.ndarray, uv: np.ndarray, pts: np.ndarray, k: Intrinsics
) -> np.ndarray:
    proj, _ = project_points(transform_points(invert_transform(base_T_cam), pts), k)
    r = (proj - uv).ravel()
    return np.nan_to_num(r, nan=1e3)


def fit_target(
    det: Detections,
    target: CalibrationTarget,
    intrinsics: Intrinsics,
    prior_base_T_cam: np.ndarray,
    floor: FloorFit | None = None,
    *,
    min_points: int = 12,
    source: str = "<frame>",
) -> TargetFit:
    """6-DoF pose from target correspondences (``cv2.solvePnP``, then fused with ``floor``).

    Raises :class:`CalibrationError` with fewer than ``min_points`` detected target points.
    """
    uv, pts, _ = correspondences(det, target)
    if len(uv) < min_points:
        raise CalibrationError(
            f"{source}: too few markers for a 6-DoF fit: {len(det.markers)} floor markers and "
            f"{len(det.board_ids)} board corners = {len(uv)} points, need {min_points}; put the "
            "calibration mat in view, or use --mode plane (height, roll, pitch only)"
        )
    cam_T_base0 = invert_transform(prior_base_T_cam)
    rvec0, _ = cv2.Rodrigues(cam_T_base0[:3, :3])
    tvec0 = cam_T_base0[:3, 3].reshape(3, 1)
    obj = pts.reshape(-1, 1, 3).astype(np.float64)
    img = uv.reshape(-1, 1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(
        obj,
        img,
        intrinsics.K,
        None,
        rvec0.copy(),
        tvec0.copy(),
        useExtrinsicGuess=True,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        raise CalibrationError(f"{source}: cv2.solvePnP found no pose for {len(uv)} points")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, None, rvec, tvec)
    rot, _ = cv2.Rodrigues(rvec)
    pnp = invert_transform(make_transform(rot, tvec.ravel()))
    pnp_rms = float(np.sqrt(np.mean(_reproj_residual(pnp, uv, pts, intrinsics) ** 2) * 2))
    fused = fused_rms = None
    if floor is not None:
        p0 = params_from_base_T_cam(pnp)
        fixed = (floor.height_m, floor.roll_rad, floor.pitch_rad)

        def resid(q: np.ndarray) -> np.ndarray:
            p = np.array([q[0], q[1], fixed[0], fixed[1], fixed[2], q[2]])
            return _reproj_residual(base_T_cam_from_params(p), uv, pts, intrinsics)

        sol = least_squares(resid, p0[[0, 1, 5]], method="lm")
        q = sol.x
        fused = base_T_cam_from_params(np.array([q[0], q[1], *fixed, q[2]]))
        fused_rms = float(np.sqrt(np.mean(sol.fun**2) * 2))
    return TargetFit(
        pnp_base_T_cam=pnp,
        fused_base_T_cam=fused,
        n_points=len(uv),
        pnp_rms_px=pnp_rms,
        fused_rms_px=fused_rms,
    )


# --- mounts --------------------------------------------------------------------------------------


def mount_from_base_T_cam(base_T_parent: np.ndarray, base_T_cam: np.ndarray) -> np.ndarray:
    """``parent_T_camlink`` (as written in mounts.toml) that puts the camera at ``base_T_cam``."""
    return invert_transform(base_T_parent) @ base_T_cam @ invert_transform(CAMLINK_T_CAM)


@dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit_frame`: the believed and fitted ``base_T_cam`` and the evidence."""

    mode: str
    believed_base_T_cam: np.ndarray
    fitted_base_T_cam: np.ndarray
    floor: FloorFit
    target: TargetFit | None
    detections: Detections


def fit_frame(
    frame: RgbdFrame,
    believed_base_T_cam: np.ndarray,
    target: CalibrationTarget,
    *,
    mode: str = "auto",
    depth_range: tuple[float, float] = (0.1, 10.0),
    min_points: int = 12,
    noise_f_px: float = D435_DEPTH_F_PX,
) -> FitResult:
    """Fit one frame (see the module docstring). ``mode``: ``plane`` (height, roll, pitch),
    ``6dof`` (needs the target in view) or ``auto`` (6 DoF when enough target points are seen)."""
    if mode not in MODES:
        raise CalibrationError(f"fit mode {mode!r} is not one of {', '.join(MODES)}")
    validate_frame(frame)
    floor = fit_floor(
        frame,
        believed_base_T_cam,
        depth_range=depth_range,
        noise_f_px=noise_f_px,
        surface_height_m=target.thickness,
    )
    det = detect_target(frame, target)
    tfit = None
    if mode == "6dof" or (mode == "auto" and det.n_points >= min_points):
        tfit = fit_target(
            det,
            target,
            frame.intrinsics,
            believed_base_T_cam,
            floor,
            min_points=min_points,
            source=frame.source,
        )
    if tfit is not None and tfit.fused_base_T_cam is not None:
        fitted, used = tfit.fused_base_T_cam, "6dof"
    else:
        fitted, used = pose_with_floor(believed_base_T_cam, floor), "plane"
    return FitResult(
        mode=used,
        believed_base_T_cam=believed_base_T_cam,
        fitted_base_T_cam=fitted,
        floor=floor,
        target=tfit,
        detections=det,
    )
