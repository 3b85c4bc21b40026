"""``check``: does a mount config put the calibration markers where they really are?

For one camera of a mount config: detect the target's markers in an RGB-D frame (rendered in the
calibration scene with the TRUE mounts, or recorded on the robot), deproject each marker centre
with the frame's depth and the CONFIGURED intrinsics and ``base_T_cam``, and report its 3D error
against the marker's known base position (metres). Also: do the configured intrinsics agree with
the configured field of view / the frame's own intrinsics, and do MuJoCo and pinocchio agree on
``base_T_cam``?
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import numpy as np

from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.detect import Detections, correspondences, detect_target
from traj_vln_mj.extrinsics.frames_io import RgbdFrame
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    Intrinsics,
    deproject_pixels,
    invert_transform,
    make_transform,
    matrix_to_rpy,
    project_points,
    rotation_angle,
    transform_points,
)
from traj_vln_mj.robot import CameraMount, PinocchioCameras

#: Defaults of the pass/fail thresholds.
DEFAULT_TOLERANCE_M = 0.02
DEFAULT_MIN_MARKERS = 4


@dataclass(frozen=True)
class MarkerError:
    """One floor marker: known and deprojected centre (base frame, metres), error components."""

    id: int
    pixel: tuple[float, float]
    known: tuple[float, float, float]
    measured: tuple[float, float, float]
    error: tuple[float, float, float]
    error_norm: float
    error_xy: float


def marker_center_pixel(corners: np.ndarray) -> np.ndarray:
    """Projective centre of a square marker: intersection of its diagonals (pixels)."""
    c = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    h = np.hstack([c, np.ones((4, 1))])
    d1, d2 = np.cross(h[0], h[2]), np.cross(h[1], h[3])
    p = np.cross(d1, d2)
    return p[:2] / p[2] if abs(p[2]) > 1e-12 else c.mean(axis=0)


def median_depth(depth: np.ndarray, uv: np.ndarray, radius: int = 2) -> np.ndarray:
    """(N,) median of the valid depths (metres) in a (2r+1)^2 window around each pixel; NaN if
    none is valid."""
    h, w = depth.shape
    out = np.full(len(uv), np.nan)
    for i, (u, v) in enumerate(np.asarray(uv, dtype=np.float64).reshape(-1, 2)):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        c, r = int(round(u)), int(round(v))
        win = depth[max(r - radius, 0) : r + radius + 1, max(c - radius, 0) : c + radius + 1]
        vals = win[np.isfinite(win) & (win > 0)]
        if vals.size:
            out[i] = float(np.median(vals))
    return out


def marker_errors(
    frame: RgbdFrame,
    det: Detections,
    target: CalibrationTarget,
    intrinsics: Intrinsics,
    base_T_cam: np.ndarray,
) -> list[MarkerError]:
    """Deproject each detected marker centre with ``intrinsics`` + ``base_T_cam`` and the frame's
    depth; compare with the marker's known base position. Markers without depth are skipped."""
    known = target.marker_centers_base()
    out = []
    for mid in sorted(det.markers):
        uv = marker_center_pixel(det.markers[mid])
        d = median_depth(frame.depth, uv[None])
        p = deproject_pixels(uv[None], d, intrinsics, base_T_cam)[0]
        if not np.all(np.isfinite(p)):
            continue
        e = p - known[mid]
        out.append(
            MarkerError(
                id=mid,
                pixel=(float(uv[0]), float(uv[1])),
                known=tuple(map(float, known[mid])),
                measured=tuple(map(float, p)),
                error=tuple(map(float, e)),
                error_norm=float(np.linalg.norm(e)),
                error_xy=float(np.linalg.norm(e[:2])),
            )
        )
    return out


def reprojection_rms(
    det: Detections, target: CalibrationTarget, intrinsics: Intrinsics, base_T_cam: np.ndarray
) -> float:
    """RMS (pixels) between detected target points and their known positions projected with
    ``intrinsics`` and ``base_T_cam``; NaN without points."""
    uv, pts, _ = correspondences(det, target)
    if len(uv) == 0:
        return float("nan")
    proj, _ = project_points(transform_points(invert_transform(base_T_cam), pts), intrinsics)
    return float(np.sqrt(np.nanmean(np.sum((proj - uv) ** 2, axis=1))))


# --- intrinsics ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class IntrinsicsCheck:
    """Configured intrinsics vs a reference (what the sensor renders / reports) and the FOV."""

    configured: dict
    fovx_deg: float
    fovy_deg: float
    reference: dict | None
    reference_source: str
    max_focal_diff_pct: float
    max_center_diff_px: float
    expected_fov_deg: tuple[float, float] | None
    fov_diff_deg: tuple[float, float] | None
    ok: bool
    problems: list[str] = field(default_factory=list)


def check_intrinsics(
    configured: Intrinsics,
    reference: Intrinsics | None = None,
    *,
    reference_source: str = "",
    expected_fov_deg: tuple[float, float] | None = None,
    focal_tol_pct: float = 1.0,
    center_tol_px: float = 5.0,
    fov_tol_deg: float = 1.0,
) -> IntrinsicsCheck:
    """Compare configured intrinsics with a reference K (the rendered camera, or the frame's own
    intrinsics JSON) and with an expected (horizontal, vertical) field of view in degrees."""
    problems = []
    focal = center = 0.0
    if reference is not None:
        if (reference.width, reference.height) != (configured.width, configured.height):
            problems.append(
                f"image size {configured.width}x{configured.height} configured but "
                f"{reference.width}x{reference.height} in {reference_source}"
            )
            reference_cmp = reference.scaled(configured.width, configured.height)
        else:
            reference_cmp = reference
        focal = 100 * max(
            abs(configured.fx / reference_cmp.fx - 1), abs(configured.fy / reference_cmp.fy - 1)
        )
        center = max(abs(configured.cx - reference_cmp.cx), abs(configured.cy - reference_cmp.cy))
        if focal > focal_tol_pct:
            problems.append(
                f"focal lengths differ by {focal:.2f}% from {reference_source} "
                f"(configured fx={configured.fx:.1f}, fy={configured.fy:.1f}; "
                f"reference fx={reference_cmp.fx:.1f}, fy={reference_cmp.fy:.1f})"
            )
        if center > center_tol_px:
            problems.append(
                f"principal point differs by {center:.1f} px from {reference_source} "
                f"(configured ({configured.cx:.1f}, {configured.cy:.1f}), reference "
                f"({reference_cmp.cx:.1f}, {reference_cmp.cy:.1f}))"
            )
    fov_diff = None
    if expected_fov_deg is not None:
        fov_diff = (
            configured.fovx_deg - expected_fov_deg[0],
            configured.fovy_deg - expected_fov_deg[1],
        )
        if max(abs(fov_diff[0]), abs(fov_diff[1])) > fov_tol_deg:
            problems.append(
                f"configured K gives a {configured.fovx_deg:.1f} x {configured.fovy_deg:.1f} deg "
                f"field of view, expected {expected_fov_deg[0]:.1f} x {expected_fov_deg[1]:.1f}"
            )
    return IntrinsicsCheck(
        configured=configured.as_dict(),
        fovx_deg=configured.fovx_deg,
        fovy_deg=configured.fovy_deg,
        reference=reference.as_dict() if reference else None,
        reference_source=reference_source,
        max_focal_diff_pct=focal,
        max_center_diff_px=center,
        expected_fov_deg=expected_fov_deg,
        fov_diff_deg=fov_diff,
        ok=not problems,
        problems=problems,
    )


def rendered_intrinsics(model, cam_id: int) -> Intrinsics:
    """The pinhole K a compiled MuJoCo camera renders (``resolution``, ``sensorsize``,
    ``intrinsic``; the inverse of what ``traj_vln_mj.robot.model`` writes)."""
    w, h = (int(v) for v in model.cam_resolution[cam_id])
    sx, sy = (float(v) for v in model.cam_sensorsize[cam_id])
    fxl, fyl, pxl, pyl = (float(v) for v in model.cam_intrinsic[cam_id])
    if sx <= 0 or sy <= 0:  # fovy-only camera: square pixels, centred
        return Intrinsics.from_fovy(float(model.cam_fovy[cam_id]), w, h)
    return Intrinsics(
        fx=fxl / sx * w,
        fy=fyl / sy * h,
        cx=(w - 1) / 2.0 - pxl / sx * w,
        cy=(h - 1) / 2.0 - pyl / sy * h,
        width=w,
        height=h,
    )


# --- base_T_cam agreement ------------------------------------------------------------------------


def pose_dict(base_T_cam: np.ndarray) -> dict[str, float]:
    """Camera pose in the base frame as the mounts are written: x, y, z (m) and URDF roll, pitch,
    yaw (deg) of the camera body frame (camlink: x forward, z up)."""
    base_T_camlink = base_T_cam @ invert_transform(CAMLINK_T_CAM)
    r, p, y = (math.degrees(a) for a in matrix_to_rpy(base_T_camlink[:3, :3]))
    x, yy, z = (float(v) for v in base_T_cam[:3, 3])
    return {"x": x, "y": yy, "z": z, "roll_deg": r, "pitch_deg": p, "yaw_deg": y}


def pose_difference(a_T: np.ndarray, b_T: np.ndarray) -> dict[str, float]:
    """Translation (mm) and rotation (deg) between two base_T_cam poses."""
    return {
        "translation_mm": 1000 * float(np.linalg.norm(a_T[:3, 3] - b_T[:3, 3])),
        "rotation_deg": math.degrees(rotation_angle(a_T, b_T)),
    }


def mujoco_vs_pinocchio(
    mounts: Mapping[str, CameraMount],
    camera: str,
    *,
    robot_xml=None,
    joints: Mapping[str, float] | None = None,
) -> dict:
    """``base_T_cam`` of ``camera`` from MuJoCo (a calibration rig built with ``mounts``) and from
    pinocchio (:class:`PinocchioCameras`), and from the mount formula (parent body FK + mount)."""

    rig = build_rig(mounts, robot_xml=robot_xml, joints=joints)
    try:
        mj = rig.base_T_cam(camera)
        q = rig.joint_positions()
        m = rig.model
        parent = rig.mounts[camera].parent
        bid = m.body(parent).id

        world_T_parent = make_transform(rig.data.xmat[bid].reshape(3, 3), rig.data.xpos[bid])
        formula = (
            invert_transform(rig.robot.world_T_base())
            @ world_T_parent
            @ rig.mounts[camera].parent_T_cam
        )
    finally:
        rig.close()
    pin_T = PinocchioCameras(robot_xml, mounts=mounts).base_T_cam(camera, q)
    return {
        "mujoco": mj.tolist(),
        "pinocchio": pin_T.tolist(),
        "mujoco_vs_pinocchio": pose_difference(mj, pin_T),
        "mujoco_vs_mount_formula": pose_difference(mj, formula),
    }


# --- the check -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckResult:
    """Outcome of :func:`check_frame` (see the module docstring). Errors in metres."""

    camera: str
    markers: list[MarkerError]
    mean_error_m: float
    max_error_m: float
    reprojection_rms_px: float
    n_markers: int
    n_board_corners: int
    tolerance_m: float
    intrinsics: IntrinsicsCheck
    configured_pose: dict[str, float]
    agreement: dict | None
    ok: bool
    problems: list[str]

    def to_json(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def check_frame(
    frame: RgbdFrame,
    mount: CameraMount,
    base_T_cam: np.ndarray,
    target: CalibrationTarget,
    *,
    reference_intrinsics: Intrinsics | None = None,
    reference_source: str = "the frame's intrinsics",
    expected_fov_deg: tuple[float, float] | None = None,
    tolerance_m: float = DEFAULT_TOLERANCE_M,
    min_markers: int = DEFAULT_MIN_MARKERS,
    agreement: dict | None = None,
) -> CheckResult:
    """Check a configured camera (``mount`` intrinsics, ``base_T_cam`` from its mount and the
    joint state) against one frame. Raises :class:`CalibrationError` if fewer than
    ``min_markers`` floor markers are detected with depth."""
    det = detect_target(frame, target)
    errors = marker_errors(frame, det, target, mount.intrinsics, base_T_cam)
    if len(errors) < min_markers:
        raise CalibrationError(
            f"{frame.source}: {len(det.markers)} floor markers detected ({len(errors)} with "
            f"depth), need at least {min_markers}: is the calibration mat in view of camera "
            f"{mount.name!r}, lit and unoccluded? (known ids: "
            f"{', '.join(str(m.id) for m in target.markers)})"
        )
    norms = np.array([e.error_norm for e in errors])
    intr = check_intrinsics(
        mount.intrinsics,
        reference_intrinsics or frame.intrinsics,
        reference_source=reference_source,
        expected_fov_deg=expected_fov_deg,
    )
    problems = []
    if norms.max() > tolerance_m:
        worst = errors[int(np.argmax(norms))]
        problems.append(
            f"marker errors up to {1000 * norms.max():.0f} mm (marker {worst.id}), tolerance "
            f"{1000 * tolerance_m:.0f} mm: the configured mount or intrinsics are off; run "
            "`python -m traj_vln_mj.extrinsics fit`"
        )
    problems += intr.problems
    if agreement is not None:
        diff = agreement["mujoco_vs_pinocchio"]
        if diff["translation_mm"] > 0.1 or diff["rotation_deg"] > 0.01:
            problems.append(
                f"MuJoCo and pinocchio disagree on base_T_cam by {diff['translation_mm']:.2f} mm "
                f"/ {diff['rotation_deg']:.3f} deg"
            )
    return CheckResult(
        camera=mount.name,
        markers=errors,
        mean_error_m=float(norms.mean()),
        max_error_m=float(norms.max()),
        reprojection_rms_px=reprojection_rms(det, target, mount.intrinsics, base_T_cam),
        n_markers=len(errors),
        n_board_corners=len(det.board_ids),
        tolerance_m=tolerance_m,
        intrinsics=intr,
        configured_pose=pose_dict(base_T_cam),
        agreement=agreement,
        ok=not problems,
        problems=problems,
    )


def check_markdown(result: CheckResult) -> str:
    """Human-readable report of a check."""
    r = result
    lines = [
        f"# Extrinsics check: camera `{r.camera}`",
        "",
        f"**{'PASS' if r.ok else 'FAIL'}**: {r.n_markers} markers, mean error "
        f"{1000 * r.mean_error_m:.1f} mm, max {1000 * r.max_error_m:.1f} mm (tolerance "
        f"{1000 * r.tolerance_m:.0f} mm); reprojection RMS {r.reprojection_rms_px:.2f} px over "
        f"marker corners and {r.n_board_corners} board corners.",
        "",
    ]
    lines += [f"- {p}" for p in r.problems]
    p = r.configured_pose
    lines += [
        "",
        "Configured camera pose in the base frame: "
        f"x {p['x']:.4f} m, y {p['y']:.4f} m, z (height) {p['z']:.4f} m, roll "
        f"{p['roll_deg']:.2f} deg, pitch {p['pitch_deg']:.2f} deg, yaw {p['yaw_deg']:.2f} deg.",
        "",
        "| marker | known x, y (m) | measured x, y, z (m) | dx, dy, dz (mm) | error (mm) |",
        "|---:|---|---|---|---:|",
    ]
    for e in r.markers:
        lines.append(
            f"| {e.id} | {e.known[0]:.3f}, {e.known[1]:.3f} | {e.measured[0]:.3f}, "
            f"{e.measured[1]:.3f}, {e.measured[2]:.3f} | {1000 * e.error[0]:+.0f}, "
            f"{1000 * e.error[1]:+.0f}, {1000 * e.error[2]:+.0f} | {1000 * e.error_norm:.1f} |"
        )
    i = r.intrinsics
    lines += [
        "",
        f"Intrinsics: configured fx {i.configured['fx']:.1f}, fy {i.configured['fy']:.1f}, "
        f"cx {i.configured['cx']:.1f}, cy {i.configured['cy']:.1f} = "
        f"{i.fovx_deg:.1f} x {i.fovy_deg:.1f} deg field of view; vs {i.reference_source}: "
        f"focal {i.max_focal_diff_pct:.2f}%, principal point {i.max_center_diff_px:.1f} px.",
    ]
    if r.agreement is not None:
        a, f = r.agreement["mujoco_vs_pinocchio"], r.agreement["mujoco_vs_mount_formula"]
        lines.append(
            f"base_T_cam: MuJoCo vs pinocchio {a['translation_mm']:.4f} mm / "
            f"{a['rotation_deg']:.5f} deg; MuJoCo vs mount formula {f['translation_mm']:.4f} mm /"
            f" {f['rotation_deg']:.5f} deg."
        )
    return "\n".join(lines) + "\n"
