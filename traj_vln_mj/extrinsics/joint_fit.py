"""Joint estimation: the head mount and the target's placement together, from several waist poses.

A single view fixes the camera relative to the target, so on a real robot a single-pose fit is
only as good as the mat's placement (1 cm off on the floor = 1 cm off in the mount). Seen from
several torso poses of a robot whose feet do not move, the camera moves on a known path (forward
kinematics of the recorded joint states and IMU: :meth:`PinocchioCameras.base_T_cam`), which
separates the two: this module solves, by nonlinear least squares
(``scipy.optimize.least_squares``) over the reprojection residuals of every detected marker and
ChArUco corner in every view,

- the mount ``parent_T_camlink = [Rz(yaw) Ry(pitch) Rx(roll) | (x, y, z)]`` (all six, the
  parameters of ``mounts.toml``; metres, radians), and
- the placement ``base_T_layout`` of the layout frame (the frame the target TOML describes, where
  the layout says it is: nominally the base frame): on the floor (``Placement.FLOOR``: x, y, yaw;
  the mat lies flat on the floor the robot stands on) or anywhere (``Placement.FREE``: six, e.g. a
  board on a wall).

Each view ``i``: ``cam_T_layout = inv(base_T_parent_i @ parent_T_camlink @ CAMLINK_T_CAM) @
base_T_layout``. A hand-measured placement is optional: given (``prior_sigma_m`` /
``prior_sigma_deg``), the layout's placement enters as a Gaussian prior, not as the truth.

Uncertainty: the covariance ``inv(J^T J / s^2 + prior information)`` at the solution, with
``s^2`` the residual variance (sum of squared pixel residuals / (pixel residuals - parameters)).
Observability: the singular values of the column-normalised Jacobian; a direction below
``rank_tolerance`` is undetermined and the parameters it moves are named (a yaw-only pose set
cannot tell the mount's rotation about the waist-yaw axis from the mat's: rotating both about that
vertical axis changes no pixel). Degenerate sets are refused with the reason before any fit.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

import numpy as np
from scipy.optimize import least_squares

from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    Intrinsics,
    invert_transform,
    make_transform,
    matrix_to_rpy,
    project_points,
    rpy_to_matrix,
    transform_points,
)

#: The mount's parameters (parent_T_camlink: metres, radians), in the fit's order.
MOUNT_PARAMS = ("x", "y", "z", "roll", "pitch", "yaw")
_ANGLES = {"roll", "pitch", "yaw", "layout_roll", "layout_pitch", "layout_yaw"}


class Placement(StrEnum):
    """How the target's layout frame may lie relative to the robot's base frame."""

    FLOOR = "floor"  # flat on the floor: x, y, yaw
    FREE = "free"  # anywhere: x, y, z, roll, pitch, yaw


PLACEMENT_PARAMS = {
    Placement.FLOOR: ("layout_x", "layout_y", "layout_yaw"),
    Placement.FREE: (
        "layout_x",
        "layout_y",
        "layout_z",
        "layout_roll",
        "layout_pitch",
        "layout_yaw",
    ),
}


class DegenerateViewsError(CalibrationError):
    """The views cannot determine the mount (one pose, points on a line, yaw only, ...)."""


@dataclass(frozen=True, kw_only=True)
class View:
    """One frame's evidence. ``base_T_parent``: 4x4 pose of the mount's parent body in the base
    frame from the frame's body state (forward kinematics); ``uv`` (N, 2) undistorted pixels of
    detected target points and ``layout_pts`` (N, 3) their layout-frame positions (metres);
    ``waist``: (yaw, roll, pitch) joint positions (rad) the frame was taken in.
    ``depth_pts`` (M, 3) / ``depth_m`` (M,) / ``depth_std_m`` (M,): layout points (marker
    centres) with the depth measured there and its noise, for the optional depth scale."""

    source: str
    base_T_parent: np.ndarray
    uv: np.ndarray
    layout_pts: np.ndarray
    labels: tuple[str, ...]
    intrinsics: Intrinsics
    waist: tuple[float, float, float] = (0.0, 0.0, 0.0)
    depth_pts: np.ndarray | None = None
    depth_m: np.ndarray | None = None
    depth_std_m: np.ndarray | None = None
    #: (N,) / (M,) group index of each point and depth point (None: all in group 0).
    groups: np.ndarray | None = None
    depth_groups: np.ndarray | None = None

    @property
    def n_points(self) -> int:
        """Detected target points."""
        return len(self.uv)


@dataclass(frozen=True, kw_only=True)
class JointFitConfig:
    """Options of :func:`fit_joint` (angles in degrees, lengths in metres, pixels)."""

    placement: Placement = Placement.FLOOR
    #: Hand-measured placement as a prior: std of its x, y (z) and of its angles; None = no prior.
    prior_sigma_m: float | None = None
    prior_sigma_deg: float | None = None
    min_poses: int = 3
    min_points_per_view: int = 8
    #: Two views whose parent bodies differ by less than this (deg and 5 mm) are one pose.
    same_pose_deg: float = 0.5
    #: Relative singular value of the column-normalised Jacobian below which a direction counts
    #: as undetermined.
    rank_tolerance: float = 1e-4
    #: Points whose residual exceeds max(this, 5 sigma) pixels are dropped and the fit redone.
    outlier_px: float = 3.0
    #: Also estimate a depth scale (measured depth = scale x true depth) from the depth at the
    #: marker centres; a depth residual of one noise std weighs as ``depth_weight_px`` pixels.
    depth_scale: bool = False
    depth_weight_px: float = 0.5
    #: The target's rigid pieces (sheets laid independently: their relative placement unknown),
    #: each with its own placement; the default is one piece, the whole layout.
    groups: tuple[str, ...] = ("layout",)

    @property
    def n_placement(self) -> int:
        """Number of placement parameters (all groups)."""
        return len(PLACEMENT_PARAMS[self.placement]) * len(self.groups)

    @property
    def has_prior(self) -> bool:
        """True when the layout's placement enters as a prior."""
        return self.prior_sigma_m is not None and self.prior_sigma_deg is not None


class Observability(NamedTuple):
    """Singular values (relative to the largest) of the column-normalised Jacobian, its
    condition number, numerical rank and the parameters the undetermined directions move."""

    singular_values: np.ndarray
    condition: float
    rank: int
    undetermined: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when every parameter is determined."""
        return not self.undetermined


@dataclass(frozen=True)
class JointFit:
    """Outcome of :func:`fit_joint` (metres and radians; ``std`` 1-sigma of ``params``)."""

    names: tuple[str, ...]
    params: np.ndarray
    std: np.ndarray
    covariance: np.ndarray
    parent_T_camlink: np.ndarray
    base_T_layout: np.ndarray
    sigma_px: float
    rms_px: float
    initial_view_rms_px: tuple[float, ...]
    view_rms_px: tuple[float, ...]
    view_residuals: tuple[np.ndarray, ...]
    n_points: int
    n_outliers: int
    n_poses: int
    observability: Observability
    #: The fitted depth scale (measured / true), None when not estimated.
    depth_scale: float | None = None
    #: ``base_T_layout`` of every group (the first is ``base_T_layout``).
    base_T_groups: tuple[np.ndarray, ...] = ()

    def value(self, name: str) -> float:
        """One parameter by name."""
        return float(self.params[self.names.index(name)])

    def sigma(self, name: str) -> float:
        """One parameter's standard deviation by name."""
        return float(self.std[self.names.index(name)])


# --- parameterisation ----------------------------------------------------------------------------


def mount_params(parent_T_camlink: np.ndarray) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw) of a mount transform (metres, URDF rpy radians)."""
    T = np.asarray(parent_T_camlink, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_rpy(T[:3, :3])])


def mount_from_params(p: np.ndarray) -> np.ndarray:
    """4x4 ``parent_T_camlink`` from (x, y, z, roll, pitch, yaw)."""
    return make_transform(rpy_to_matrix(p[3:6]), p[0:3])


def layout_from_params(q: np.ndarray, placement: Placement) -> np.ndarray:
    """4x4 ``base_T_layout`` from the placement parameters (see :data:`PLACEMENT_PARAMS`)."""
    if placement is Placement.FLOOR:
        return make_transform(rpy_to_matrix((0.0, 0.0, q[2])), (q[0], q[1], 0.0))
    return make_transform(rpy_to_matrix(q[3:6]), q[0:3])


def layout_params(base_T_layout: np.ndarray, placement: Placement) -> np.ndarray:
    """Inverse of :func:`layout_from_params` (a floor placement keeps x, y and yaw)."""
    full = np.concatenate([base_T_layout[:3, 3], matrix_to_rpy(base_T_layout[:3, :3])])
    return full[[0, 1, 5]] if placement is Placement.FLOOR else full


def param_names(cfg: JointFitConfig) -> tuple[str, ...]:
    """Names of the fitted parameters in order: the mount's six, each group's placement
    (``layout_x`` ... for the default single group, ``<group>_x`` ... otherwise), the depth
    scale."""
    names = list(MOUNT_PARAMS)
    for g in cfg.groups:
        names += [f"{g}_{p.removeprefix('layout_')}" for p in PLACEMENT_PARAMS[cfg.placement]]
    return tuple(names) + (("depth_scale",) if cfg.depth_scale else ())


def initial_params(parent_T_camlink: np.ndarray, cfg: JointFitConfig) -> np.ndarray:
    """The believed mount, every group where the layout says, a depth scale of 1."""
    return np.concatenate(
        [mount_params(parent_T_camlink), np.zeros(cfg.n_placement), [1.0] * cfg.depth_scale]
    )


def group_layouts(theta: np.ndarray, cfg: JointFitConfig) -> list[np.ndarray]:
    """4x4 ``base_T_layout`` of every group from the parameters."""
    k = len(PLACEMENT_PARAMS[cfg.placement])
    return [
        layout_from_params(theta[6 + i * k : 6 + (i + 1) * k], cfg.placement)
        for i in range(len(cfg.groups))
    ]


def layout_points_in_base(
    pts: np.ndarray, groups: np.ndarray | None, layouts: list[np.ndarray]
) -> np.ndarray:
    """(N, 3) layout points in the base frame, each moved by its group's ``base_T_layout``."""
    if groups is None or len(layouts) == 1:
        return transform_points(layouts[0], pts)
    out = np.empty_like(pts, dtype=np.float64)
    for g, L in enumerate(layouts):
        mask = groups == g
        if mask.any():
            out[mask] = transform_points(L, pts[mask])
    return out


# --- residuals -----------------------------------------------------------------------------------


def _view_residuals(
    theta: np.ndarray, views: Sequence[View], cfg: JointFitConfig
) -> list[np.ndarray]:
    M = mount_from_params(theta[:6])
    Ls = group_layouts(theta, cfg)
    out = []
    for v in views:
        cam_T_base = invert_transform(v.base_T_parent @ M @ CAMLINK_T_CAM)
        pts = layout_points_in_base(v.layout_pts, v.groups, Ls)
        uv, _ = project_points(transform_points(cam_T_base, pts), v.intrinsics)
        out.append(np.nan_to_num(uv - v.uv, nan=1e3))
    return out


def _depth_residuals(theta: np.ndarray, views: Sequence[View], cfg: JointFitConfig) -> np.ndarray:
    """Depth residuals at the marker centres (pixel-equivalent units), empty without a scale."""
    if not cfg.depth_scale:
        return np.zeros(0)
    M = mount_from_params(theta[:6])
    Ls = group_layouts(theta, cfg)
    scale = theta[6 + cfg.n_placement]
    out = []
    for v in views:
        if v.depth_pts is None or not len(v.depth_pts):
            continue
        cam_T_base = invert_transform(v.base_T_parent @ M @ CAMLINK_T_CAM)
        pts = layout_points_in_base(v.depth_pts, v.depth_groups, Ls)
        z = transform_points(cam_T_base, pts)[:, 2]
        out.append((v.depth_m - scale * z) / v.depth_std_m * cfg.depth_weight_px)
    return np.concatenate(out) if out else np.zeros(0)


def _data_residuals(theta: np.ndarray, views: Sequence[View], cfg: JointFitConfig) -> np.ndarray:
    """Pixel residuals of every view, then the depth residuals (no prior rows)."""
    px = np.concatenate([e.ravel() for e in _view_residuals(theta, views, cfg)])
    return np.concatenate([px, _depth_residuals(theta, views, cfg)])


def _prior_weights(cfg: JointFitConfig) -> np.ndarray:
    names = PLACEMENT_PARAMS[cfg.placement]
    sig_m = cfg.prior_sigma_m or math.inf
    sig_r = math.radians(cfg.prior_sigma_deg) if cfg.prior_sigma_deg else math.inf
    one = [1.0 / (sig_r if n in _ANGLES else sig_m) for n in names]
    return np.array(one * len(cfg.groups))


def _residual_vector(theta: np.ndarray, views: Sequence[View], cfg: JointFitConfig) -> np.ndarray:
    r = _data_residuals(theta, views, cfg)
    if cfg.has_prior:
        r = np.concatenate([r, theta[6 : 6 + cfg.n_placement] * _prior_weights(cfg)])
    return r


def _numeric_jacobian(theta: np.ndarray, views: Sequence[View], cfg: JointFitConfig) -> np.ndarray:
    """Central-difference Jacobian of the data residuals (no prior rows)."""
    cols = []
    for j in range(len(theta)):
        h = 1e-6
        tp, tm = theta.copy(), theta.copy()
        tp[j] += h
        tm[j] -= h
        cols.append((_data_residuals(tp, views, cfg) - _data_residuals(tm, views, cfg)) / (2 * h))
    return np.stack(cols, axis=1)


# --- observability and degeneracy ----------------------------------------------------------------


def observability(
    jac: np.ndarray,
    names: tuple[str, ...],
    *,
    tolerance: float = 1e-4,
    prior: np.ndarray | None = None,
) -> Observability:
    """Rank analysis of a residual Jacobian ``jac`` (rows: residuals, columns: ``names``):
    singular values of the column-normalised Jacobian (so metres and radians compare), with the
    optional ``prior`` weights (per placement parameter, the columns after the mount's six) as
    rows."""
    J = np.asarray(jac, dtype=np.float64)
    if prior is not None:
        rows = np.zeros((len(prior), J.shape[1]))
        rows[:, 6 : 6 + len(prior)] = np.diag(prior)
        J = np.vstack([J, rows])
    norms = np.linalg.norm(J, axis=0)
    norms[norms == 0] = 1.0
    _, s, vt = np.linalg.svd(J / norms, full_matrices=False)
    rel = s / s[0] if s[0] > 0 else np.zeros_like(s)
    null = vt[rel < tolerance]
    moved = np.linalg.norm(null, axis=0) if len(null) else np.zeros(len(names))
    undetermined = tuple(n for n, m in zip(names, moved, strict=True) if m > 0.2)
    cond = float(1.0 / rel[-1]) if rel[-1] > 0 else math.inf
    return Observability(
        singular_values=rel,
        condition=cond,
        rank=int(np.sum(rel >= tolerance)),
        undetermined=undetermined,
    )


def distinct_poses(
    views: Sequence[View], same_pose_deg: float = 0.5, same_pose_m: float = 0.005
) -> list[int]:
    """Pose index of every view: views whose parent bodies lie within ``same_pose_deg`` and
    ``same_pose_m`` of each other's share one."""
    reps: list[np.ndarray] = []
    out = []
    for v in views:
        for i, T in enumerate(reps):
            d = invert_transform(T) @ v.base_T_parent
            ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(d[:3, :3]) - 1) / 2))))
            if ang < same_pose_deg and np.linalg.norm(d[:3, 3]) < same_pose_m:
                out.append(i)
                break
        else:
            reps.append(v.base_T_parent)
            out.append(len(reps) - 1)
    return out


def check_views(views: Sequence[View], cfg: JointFitConfig) -> int:
    """Refuse a degenerate view set with the reason; returns the number of distinct poses."""
    if not views:
        raise DegenerateViewsError("no views with the target in them: nothing to fit")
    few = [f"{v.source} ({v.n_points})" for v in views if v.n_points < cfg.min_points_per_view]
    if few:
        raise DegenerateViewsError(
            f"too few target points in {', '.join(few)}: need {cfg.min_points_per_view} per "
            "view; drop those frames or turn the torso so the mat is in view"
        )
    n_poses = max(distinct_poses(views, cfg.same_pose_deg)) + 1
    if n_poses == 1:
        raise DegenerateViewsError(
            f"all {len(views)} frames are from one waist pose: the mat's placement and the "
            "mount's x, y and yaw cannot be told apart; record the poses `extrinsics calibrate` "
            f"asks for (waist yaw and pitch), at least {cfg.min_poses}"
        )
    if n_poses < cfg.min_poses:
        raise DegenerateViewsError(
            f"the {len(views)} frames come from only {n_poses} distinct waist poses; need at "
            f"least {cfg.min_poses} (waist yaw and pitch)"
        )
    xy = np.concatenate([v.layout_pts for v in views])
    xy = xy - xy.mean(axis=0)
    s = np.linalg.svd(xy, compute_uv=False)
    if s[1] < 0.02 * s[0]:
        raise DegenerateViewsError(
            "the detected target points lie on a line: the rotation about that line is not "
            "determined; put markers on both sides of it in view (the whole mat)"
        )
    return n_poses


def analyse_views(
    views: Sequence[View], prior_parent_T_camlink: np.ndarray, cfg: JointFitConfig | None = None
) -> Observability:
    """Observability of ``views`` at the believed mount and the layout's placement (no fit)."""
    return predicted_uncertainty(views, prior_parent_T_camlink, cfg or JointFitConfig())[0]


def covariance(jac: np.ndarray, sigma_px: float, cfg: JointFitConfig) -> np.ndarray:
    """Parameter covariance ``inv(J^T J / sigma^2 + prior information)`` (pseudo-inverse)."""
    info = jac.T @ jac / max(sigma_px**2, 1e-12)
    if cfg.has_prior:
        prior = _prior_weights(cfg)
        k = len(prior)
        info[6 : 6 + k, 6 : 6 + k] += np.diag(prior**2)
    return np.linalg.pinv(info)


def predicted_uncertainty(
    views: Sequence[View], parent_T_camlink: np.ndarray, cfg: JointFitConfig, sigma_px: float = 0.5
) -> tuple[Observability, np.ndarray]:
    """What ``views`` can give before any fit: the observability at the believed mount and the
    1-sigma of every parameter for detections with ``sigma_px`` noise (metres, radians)."""
    theta = initial_params(parent_T_camlink, cfg)
    jac = _numeric_jacobian(theta, views, cfg)
    prior = _prior_weights(cfg) if cfg.has_prior else None
    obs = observability(jac, param_names(cfg), tolerance=cfg.rank_tolerance, prior=prior)
    std = np.sqrt(np.clip(np.diag(covariance(jac, sigma_px, cfg)), 0.0, None))
    return obs, std


def undetermined_message(obs: Observability) -> str:
    """Why a set is refused: which parameters it cannot determine."""
    return (
        f"these views cannot determine {', '.join(obs.undetermined)} (Jacobian rank "
        f"{obs.rank} of {len(obs.singular_values)}, condition {obs.condition:.3g}): a yaw-only "
        "pose set cannot tell the mount's rotation about the waist-yaw axis from the mat's; add "
        "waist pitch poses, or give the measured placement as a prior (--prior-sigma-mm/-deg)"
    )


# --- the fit -------------------------------------------------------------------------------------


def _solve(theta0: np.ndarray, views: Sequence[View], cfg: JointFitConfig) -> np.ndarray:
    sol = least_squares(_residual_vector, theta0, args=(views, cfg), method="lm", x_scale="jac")
    return sol.x


def fit_joint(
    views: list[View],
    prior_parent_T_camlink: np.ndarray,
    cfg: JointFitConfig | None = None,
) -> JointFit:
    """Fit the mount and the placement (see the module docstring); raises
    :class:`DegenerateViewsError` for a set that cannot determine them."""
    cfg = cfg or JointFitConfig()
    n_poses = check_views(views, cfg)
    if cfg.depth_scale and not any(v.depth_m is not None and len(v.depth_m) for v in views):
        raise DegenerateViewsError("a depth scale needs valid depth at the markers; none has")
    names = param_names(cfg)
    theta0 = initial_params(prior_parent_T_camlink, cfg)
    obs0 = analyse_views(views, prior_parent_T_camlink, cfg)
    if not obs0.ok:
        raise DegenerateViewsError(undetermined_message(obs0))
    initial = _view_residuals(theta0, views, cfg)
    theta = _solve(theta0, views, cfg)
    # one outlier pass: drop points far off the fit (a misdetected corner), refit
    res = _view_residuals(theta, views, cfg)
    flat = np.concatenate(res)
    sigma = float(np.sqrt(np.mean(flat**2)))
    limit = max(cfg.outlier_px, 5.0 * sigma)
    kept, n_out = [], 0
    for v, e in zip(views, res, strict=True):
        good = np.linalg.norm(e, axis=1) <= limit
        n_out += int((~good).sum())
        kept.append(
            v
            if good.all()
            else View(
                source=v.source,
                base_T_parent=v.base_T_parent,
                uv=v.uv[good],
                layout_pts=v.layout_pts[good],
                labels=tuple(lb for lb, g in zip(v.labels, good, strict=True) if g),
                intrinsics=v.intrinsics,
                waist=v.waist,
                depth_pts=v.depth_pts,
                depth_m=v.depth_m,
                depth_std_m=v.depth_std_m,
                groups=v.groups[good] if v.groups is not None else None,
                depth_groups=v.depth_groups,
            )
        )
    if n_out:
        check_views(kept, cfg)
        theta = _solve(theta, kept, cfg)
    views = kept
    res = _view_residuals(theta, views, cfg)
    flat = _data_residuals(theta, views, cfg)
    dof = max(len(flat) - len(theta), 1)
    s2 = float(flat @ flat / dof)
    jac = _numeric_jacobian(theta, views, cfg)
    cov = covariance(jac, math.sqrt(s2), cfg)
    prior = _prior_weights(cfg) if cfg.has_prior else None
    obs = observability(jac, names, tolerance=cfg.rank_tolerance, prior=prior)
    return JointFit(
        names=names,
        params=theta,
        std=np.sqrt(np.clip(np.diag(cov), 0.0, None)),
        covariance=cov,
        parent_T_camlink=mount_from_params(theta[:6]),
        base_T_layout=group_layouts(theta, cfg)[0],
        base_T_groups=tuple(group_layouts(theta, cfg)),
        depth_scale=float(theta[-1]) if cfg.depth_scale else None,
        sigma_px=math.sqrt(s2),
        rms_px=float(np.sqrt(np.mean(np.sum(np.concatenate(res) ** 2, axis=1)))),
        initial_view_rms_px=tuple(_rms(e) for e in initial),
        view_rms_px=tuple(_rms(e) for e in res),
        view_residuals=tuple(res),
        n_points=int(sum(v.n_points for v in views)),
        n_outliers=n_out,
        n_poses=n_poses,
        observability=obs,
    )


def _rms(e: np.ndarray) -> float:
    """RMS pixel distance of (N, 2) residuals."""
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else math.nan
