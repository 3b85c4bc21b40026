"""Camera geometry: intrinsics, frame conventions, projection and deprojection (numpy, float64).

This module is the ONE place where frame conventions are converted. Conventions:

- ``world``: z up, metres.
- ``base``: the robot base, on the floor under the pelvis, x forward, z up, yaw only.
- ``cam``: the OpenCV optical frame of a camera: z forward (optical axis), x right, y down.
- ``mjcam``: MuJoCo's camera frame: looks along -z, x right, y up.
- ``camlink``: a ROS / URDF camera body frame (e.g. ``d435_link``): x forward, y left, z up.

A transform ``a_T_b`` is a 4x4 homogeneous matrix mapping points expressed in frame ``b`` into frame
``a``: ``p_a = a_T_b @ p_b``. Pixels are ``(u, v)`` = (column, row) with pixel centres at integer
coordinates (OpenCV), so the image spans ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from traj_vln_mj.errors import ConfigError

# --- fixed rotations between camera frame conventions ---------------------------------------------

#: Pose of the OpenCV optical frame in MuJoCo's camera frame (x kept, y and z flipped).
MJCAM_T_CAM = np.diag([1.0, -1.0, -1.0, 1.0])

#: Pose of the OpenCV optical frame in a ROS camera body frame (REP 103 ``*_optical_frame``):
#: optical z = body x, optical x = -body y, optical y = -body z.
CAMLINK_T_CAM = np.array(
    [
        [0.0, 0.0, 1.0, 0.0],
        [-1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


# --- rigid transforms -----------------------------------------------------------------------------


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (metres)."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(rotation, dtype=np.float64)
    out[:3, 3] = np.asarray(translation, dtype=np.float64)
    return out


def invert_transform(a_T_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: returns ``b_T_a``."""
    rot = a_T_b[:3, :3]
    out = np.eye(4)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ a_T_b[:3, 3]
    return out


def transform_points(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a."""
    pts = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    return pts @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def rot_x(angle: float) -> np.ndarray:
    """3x3 rotation about x by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """3x3 rotation about y by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """3x3 rotation about z by ``angle`` radians."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(rpy: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """URDF roll-pitch-yaw (radians, fixed axes x then y then z) to a 3x3 rotation: Rz @ Ry @ Rx."""
    roll, pitch, yaw = (float(a) for a in rpy)
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (radians), for pitch in (-pi/2, pi/2)."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = math.asin(-max(-1.0, min(1.0, r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return np.array([roll, pitch, yaw])


def quat_wxyz_to_matrix(quat: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """Unit quaternion (w, x, y, z), MuJoCo's order, to a 3x3 rotation (normalized first)."""
    q = np.asarray(quat, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ConfigError(f"quaternion {list(q)} has no direction; give a non-zero (w, x, y, z)")
    return Rotation.from_quat(np.roll(q / n, -1)).as_matrix()


def matrix_to_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    """3x3 rotation to a unit quaternion (w, x, y, z) with w >= 0."""
    q_xyzw = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat(canonical=True)
    return np.roll(q_xyzw, 1)


def yaw_to_quat_xyzw(yaw: ArrayLike) -> np.ndarray:
    """``world_q_base`` (x, y, z, w) of headings ``yaw`` (radians, about world +z): shape
    ``yaw.shape + (4,)``, in scipy's, Rerun's and Habitat's order."""
    angles = np.asarray(yaw, dtype=np.float64)
    return Rotation.from_euler("z", angles.reshape(-1, 1)).as_quat().reshape(*angles.shape, 4)


def yaw_to_quat_wxyz(yaw: ArrayLike) -> np.ndarray:
    """``world_q_base`` (w, x, y, z), MuJoCo's order (a free joint's ``qpos[3:7]``), of headings
    ``yaw`` (radians, about world +z): shape ``yaw.shape + (4,)``."""
    return np.roll(yaw_to_quat_xyzw(yaw), 1, axis=-1)


def rpy_to_quat_wxyz(rpy: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """URDF roll-pitch-yaw (radians, fixed axes x then y then z, as :func:`rpy_to_matrix`) to a
    unit quaternion (w, x, y, z)."""
    angles = np.asarray(rpy, dtype=np.float64).reshape(3)
    return np.roll(Rotation.from_euler("xyz", angles).as_quat(), 1)


def quat_xyzw_to_yaw(quat: ArrayLike) -> float:
    """Heading (radians, about world +z) of the x axis rotated by a quaternion (x, y, z, w)."""
    return yaw_of(Rotation.from_quat(np.asarray(quat, dtype=np.float64)).as_matrix())


def yaw_of(rotation: np.ndarray) -> float:
    """Heading (radians, about world z) of a rotation's x axis."""
    r = np.asarray(rotation)
    return math.atan2(r[1, 0], r[0, 0])


def wrap_angle(angle: float) -> float:
    """Wrap radians to [-pi, pi)."""
    return float((angle + math.pi) % (2 * math.pi) - math.pi)


# --- robot base frame -----------------------------------------------------------------------------


def world_T_base_from_pose2d(x: float, y: float, yaw: float, floor_z: float = 0.0) -> np.ndarray:
    """Base frame from a planar pose: on the floor (height ``floor_z``, m) at (x, y), heading
    ``yaw`` (radians)."""
    return make_transform(rot_z(yaw), (x, y, floor_z))


def base_pose2d_from_world_T_body(world_T_body: np.ndarray, floor_z: float = 0.0) -> np.ndarray:
    """Planar base pose (x, y, yaw) under a body (e.g. the pelvis): drop height, roll and pitch."""
    return np.array([world_T_body[0, 3], world_T_body[1, 3], yaw_of(world_T_body[:3, :3])])


def world_T_base_from_body(world_T_body: np.ndarray, floor_z: float = 0.0) -> np.ndarray:
    """Base frame under a body (the pelvis): floor height ``floor_z``, yaw of the body only."""
    x, y, yaw = base_pose2d_from_world_T_body(world_T_body)
    out = world_T_base_from_pose2d(x, y, yaw)
    out[2, 3] = floor_z
    return out


# --- intrinsics -----------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, OpenCV convention (pixel centres at integers)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ConfigError(f"intrinsics {name}={value} is not finite")
        if self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"intrinsics need fx, fy > 0 pixels, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ConfigError(f"intrinsics need width, height > 0, got {self.width}x{self.height}")

    @classmethod
    def from_fovy(cls, fovy_deg: float, width: int, height: int) -> Intrinsics:
        """Square pixels and a centred principal point, as MuJoCo renders a camera with ``fovy``.

        MuJoCo's vertical field of view spans the full image height, edge to edge, so
        ``fy = height / (2 tan(fovy / 2))``; the principal point is the image centre,
        ``cx = (width - 1) / 2`` in pixel-centre coordinates.
        """
        if not 0.0 < fovy_deg < 180.0:
            raise ConfigError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
        f = height / (2.0 * math.tan(math.radians(fovy_deg) / 2.0))
        return cls(
            fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height
        )

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view (degrees) edge to edge."""
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    @property
    def fovx_deg(self) -> float:
        """Horizontal field of view (degrees) edge to edge."""
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the paper's and OpenCV's name
        """3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def K4(self) -> np.ndarray:  # noqa: N802
        """The paper's 4x4 homogeneous intrinsics (eq. 2)."""
        out = np.eye(4)
        out[:3, :3] = self.K
        return out

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera resampled to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def as_dict(self) -> dict[str, float | int]:
        """Plain dict (for JSON / TOML)."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }


# --- projection -----------------------------------------------------------------------------------


def project_points(points_cam: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) optical-frame points to pixels.

    Returns ``(uv, z)``: (N, 2) pixel coordinates and (N,) depths (metres along the optical axis).
    Points with ``z <= 0`` get NaN pixels.
    """
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intrinsics.fx * pts[:, 0] / z + intrinsics.cx
        v = intrinsics.fy * pts[:, 1] / z + intrinsics.cy
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def in_image(uv: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N,) bool: pixel lies inside the image area ``[-0.5, w-0.5) x [-0.5, h-0.5)``."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        return (
            (uv[:, 0] >= -0.5)
            & (uv[:, 0] < intrinsics.width - 0.5)
            & (uv[:, 1] >= -0.5)
            & (uv[:, 1] < intrinsics.height - 0.5)
        )


def pixel_rays(uv: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """(N, 3) optical-frame rays with z = 1 through the given pixels (``K^-1 [u, v, 1]``)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x = (uv[:, 0] - intrinsics.cx) / intrinsics.fx
    y = (uv[:, 1] - intrinsics.cy) / intrinsics.fy
    return np.stack([x, y, np.ones_like(x)], axis=1)


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth (metres) at the pixel containing each (u, v); NaN outside the image or if invalid.

    The image covers ``[-0.5, w - 0.5] x [-0.5, h - 0.5]`` (pixel centres at integers); a point
    on the outer edge (e.g. normalized v = 1.0, the bottom edge) belongs to the edge pixel.
    """
    depth = np.asarray(depth)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    h, w = depth.shape
    out = np.full(len(uv), np.nan)
    with np.errstate(invalid="ignore"):
        u, v = uv[:, 0], uv[:, 1]
        ok = np.isfinite(u) & np.isfinite(v) & (u >= -0.5) & (u <= w - 0.5)
        ok &= (v >= -0.5) & (v <= h - 0.5)
    col = np.clip(np.floor(u[ok] + 0.5), 0, w - 1).astype(int)
    row = np.clip(np.floor(v[ok] + 0.5), 0, h - 1).astype(int)
    out[ok] = depth[row, col]
    out[~np.isfinite(out) | (out <= 0)] = np.nan
    return out


def deproject_pixels(
    uv: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    base_T_cam: np.ndarray,
) -> np.ndarray:
    """The paper's eq. 3: pixels + depth -> (N, 3) points in the base frame (metres).

    ``(X, Y, Z, 1)^T = base_T_cam @ (d * K^-1 (u, v, 1)^T, 1)``, i.e. eq. 3 with the camera-to-base
    transform written ``base_T_cam``. ``depth`` is either an (H, W) depth image (sampled at the
    nearest pixel) or (N,) per-pixel z-depths in metres. Pixels with missing or non-positive depth
    give NaN rows, so the caller can skip them.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    depth = np.asarray(depth, dtype=np.float64)
    d = sample_depth(depth, uv) if depth.ndim == 2 else depth.reshape(-1).copy()
    if d.shape[0] != uv.shape[0]:
        raise ValueError(f"{uv.shape[0]} pixels but {d.shape[0]} depth values")
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    points_cam = pixel_rays(uv, intrinsics) * d[:, None]
    return transform_points(base_T_cam, points_cam)


class PathProjection(NamedTuple):
    """Result of :func:`project_base_path`.

    ``pixels``: (k, 2) kept pixel coordinates, near to far. ``kept``: (k,) indices into the input
    points. ``reasons``: one string per input point: ``"kept"``, ``"behind"`` (z <= near plane),
    ``"outside"`` (off the image), ``"occluded"`` (the depth image sees something nearer) or
    ``"duplicate"`` (same rounded pixel as, or closer than ``min_pixel_gap`` to, the last kept one).
    """

    pixels: np.ndarray
    kept: np.ndarray
    reasons: tuple[str, ...]


def project_base_path(
    world_P_future: np.ndarray,
    world_T_cam: np.ndarray,
    intrinsics: Intrinsics,
    *,
    height: float = 0.0,
    depth: np.ndarray | None = None,
    depth_tolerance: float = 0.1,
    min_pixel_gap: float = 0.0,
    near: float = 1e-3,
) -> PathProjection:
    """The paper's supervision (eqs. 5-10): project future base positions into the current camera.

    ``world_P_future``: (N, 3) future pose translations in the world, near to far; ``height`` is
    subtracted from z (eq. 8, for poses given at the agent's height; 0 for base poses on the floor).
    ``world_T_cam``: the current down-looking camera (optical frame). Each point is dropped if it is
    behind the camera, off the image, occluded (``depth`` at its pixel is smaller than its own depth
    by more than ``depth_tolerance`` metres) or a duplicate of the last kept pixel.
    """
    pts = np.asarray(world_P_future, dtype=np.float64).reshape(-1, 3).copy()
    pts[:, 2] -= height
    points_cam = transform_points(invert_transform(world_T_cam), pts)
    uv, z = project_points(points_cam, intrinsics)
    inside = in_image(uv, intrinsics)
    seen = sample_depth(depth, uv) if depth is not None else np.full(len(uv), np.nan)
    reasons: list[str] = []
    kept: list[int] = []
    last: np.ndarray | None = None
    for i in range(len(pts)):
        if not z[i] > near:
            reasons.append("behind")
        elif not inside[i]:
            reasons.append("outside")
        elif np.isfinite(seen[i]) and seen[i] < z[i] - depth_tolerance:
            reasons.append("occluded")
        elif last is not None and (
            np.array_equal(np.rint(uv[i]), np.rint(last))
            or np.linalg.norm(uv[i] - last) < min_pixel_gap
        ):
            reasons.append("duplicate")
        else:
            reasons.append("kept")
            kept.append(i)
            last = uv[i]
    kept_idx = np.asarray(kept, dtype=int)
    return PathProjection(uv[kept_idx].reshape(-1, 2), kept_idx, tuple(reasons))


def normalize_pixels(uv: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Pixels -> normalized (u / width, v / height) in [0, 1] (plan-text coordinates)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return np.clip(
        (uv + 0.5) / np.array([intrinsics.width, intrinsics.height], dtype=np.float64), 0.0, 1.0
    )


def denormalize_pixels(uv_norm: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Normalized plan-text coordinates in [0, 1] -> pixel coordinates (inverse of normalize)."""
    uv_norm = np.asarray(uv_norm, dtype=np.float64).reshape(-1, 2)
    return uv_norm * np.array([intrinsics.width, intrinsics.height], dtype=np.float64) - 0.5


def round_to_multiple(size: int, multiple: int) -> int:
    """Round an image side to the nearest positive multiple (a backbone's merged patch size)."""
    if multiple <= 1:
        return int(size)
    return max(multiple, int(round(size / multiple)) * multiple)


# --- rotation distance and robust plane fitting ---------------------------------------------------


def rotation_angle(a_R_b: np.ndarray, a_R_c: np.ndarray | None = None) -> float:
    """Angle (radians, in [0, pi]) of the rotation ``a_R_b`` or, with two, between ``b`` and ``c``.

    Accepts 3x3 rotations or 4x4 transforms (their rotation parts are used).
    """
    r = np.asarray(a_R_b, dtype=np.float64)[:3, :3]
    if a_R_c is not None:
        r = r.T @ np.asarray(a_R_c, dtype=np.float64)[:3, :3]
    c = (np.trace(r) - 1.0) / 2.0
    return float(math.acos(max(-1.0, min(1.0, c))))


class Plane(NamedTuple):
    """A plane ``normal . p + offset = 0`` with a unit ``normal`` oriented so that ``offset >= 0``
    (the normal points from the plane towards the coordinate origin, which lies ``offset`` metres
    from it). ``inliers``: (N,) bool mask over the input points (non-finite points are never
    inliers); ``rms``: RMS point-to-plane
    distance of the inliers (metres)."""

    normal: np.ndarray
    offset: float
    inliers: np.ndarray
    rms: float


def _oriented(normal: np.ndarray, offset: float) -> tuple[np.ndarray, float]:
    if offset < 0:
        return -normal, -offset
    return normal, offset


def fit_plane_lsq(
    points: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
    """Weighted least-squares plane through (N >= 3, 3) points: ``(normal, offset)``, oriented as
    :class:`Plane` (normal towards the origin). Minimises the weighted squared orthogonal
    distances (the smallest eigenvector of the weighted scatter about the weighted centroid)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 3:
        raise ValueError(f"a plane needs at least 3 points, got {len(pts)}")
    w = np.ones(len(pts)) if weights is None else np.asarray(weights, dtype=np.float64).ravel()
    w = w / w.sum()
    centroid = w @ pts
    d = pts - centroid
    scatter = (d * w[:, None]).T @ d
    _, vecs = np.linalg.eigh(scatter)
    normal = vecs[:, 0]
    return _oriented(normal, -float(normal @ centroid))


def fit_plane_ransac(
    points: np.ndarray,
    tolerance: float | np.ndarray,
    *,
    iterations: int = 300,
    refine_steps: int = 3,
    normal_prior: np.ndarray | None = None,
    max_angle: float | None = None,
    offset_range: tuple[float, float] | None = None,
    rng: np.random.Generator | None = None,
) -> Plane | None:
    """Robust plane fit (RANSAC on 3-point samples, then iterated weighted least squares).

    ``points``: (N, 3) metres. ``tolerance``: inlier distance (metres), one value or (N,) per
    point (e.g. a depth-dependent sensor noise bound); least-squares weights are ``1/tol^2``.
    Hypotheses are kept only if their oriented normal is within ``max_angle`` (radians) of
    ``normal_prior`` and their offset inside ``offset_range`` (metres) where given, so a wall is
    not taken for the floor. Returns the plane with the most inliers, or ``None`` if no hypothesis
    is admissible (too few points, or none matches the prior).
    """
    all_pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.all(np.isfinite(all_pts), axis=1)
    pts = all_pts[finite]
    n = len(pts)
    if n < 3:
        return None
    tol = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), (len(all_pts),))[finite]
    rng = rng or np.random.default_rng(0)
    idx = rng.integers(0, n, size=(iterations, 3))
    p0, p1, p2 = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-9
    normals[ok] /= norm[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, p0)
    flip = offsets < 0
    normals[flip] *= -1
    offsets[flip] *= -1
    if normal_prior is not None and max_angle is not None:
        prior = np.asarray(normal_prior, dtype=np.float64)
        prior = prior / np.linalg.norm(prior)
        ok &= normals @ prior >= math.cos(max_angle)
    if offset_range is not None:
        ok &= (offsets >= offset_range[0]) & (offsets <= offset_range[1])
    if not np.any(ok):
        return None
    # score admissible hypotheses on a subsample (fast), keep the best
    sub = pts if n <= 20000 else pts[rng.choice(n, 20000, replace=False)]
    sub_tol = tol if n <= 20000 else np.full(len(sub), float(np.median(tol)))
    cand = np.flatnonzero(ok)
    best, best_count = -1, -1
    for start in range(0, len(cand), 64):
        c = cand[start : start + 64]
        dist = np.abs(sub @ normals[c].T + offsets[c])
        counts = (dist <= sub_tol[:, None]).sum(axis=0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best, best_count = int(c[k]), int(counts[k])
    normal, offset = normals[best], float(offsets[best])
    inliers = np.abs(pts @ normal + offset) <= tol
    for _ in range(max(refine_steps, 0)):
        if inliers.sum() < 3:
            return None
        normal, offset = fit_plane_lsq(pts[inliers], 1.0 / tol[inliers] ** 2)
        inliers = np.abs(pts @ normal + offset) <= tol
    if inliers.sum() < 3:
        return None
    resid = pts[inliers] @ normal + offset
    mask = np.zeros(len(all_pts), dtype=bool)
    mask[np.flatnonzero(finite)[inliers]] = True
    return Plane(normal, offset, mask, float(np.sqrt(np.mean(resid**2))))


# --- polylines ------------------------------------------------------------------------------------


def resample_path(
    path_xy: np.ndarray, step: float, *, include_start: bool = False, keep_vertices: bool = False
) -> np.ndarray:
    """Points every ``step`` metres of arc length along an (N, 2) polyline, the final point kept.

    Returns the points at arc lengths ``step, 2 step, ...`` below the total length, then the final
    point (``include_start``: the first point before them). A polyline of one point, or of zero
    length, gives its final point (twice with ``include_start``: start and end).

    ``keep_vertices``: instead, every vertex is kept (the first included) and each segment is cut
    into equal pieces at most ``step`` long, so the points stay on the polyline's corners (a path
    planned clear of walls stays clear); ``include_start`` is then implied.
    """
    if not step > 0:
        raise ConfigError(f"resampling step must be > 0 m, got {step}")
    p = np.asarray(path_xy, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        return p.copy()
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if keep_vertices:
        return _densify(p, seg, step)
    s = step * np.arange(1, int(total / step) + 1) if total > 1e-9 else np.zeros(0)
    s = np.append(s[s < total - 1e-9], total)
    if include_start:
        s = np.concatenate([[0.0], s])
    if total <= 1e-9:
        return np.repeat(p[-1:], len(s), axis=0)
    return np.stack([np.interp(s, cum, p[:, 0]), np.interp(s, cum, p[:, 1])], axis=1)


def _densify(p: np.ndarray, seg: np.ndarray, step: float) -> np.ndarray:
    """The vertices of polyline ``p`` (N, 2) with each segment (lengths ``seg``) cut into
    ``ceil(length / step)`` equal pieces (at least one)."""
    out = [p[:1]]
    for a, b, length in zip(p[:-1], p[1:], seg, strict=True):
        n = max(1, math.ceil(length / step))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)
