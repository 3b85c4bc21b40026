"""Drifting odometry: the robot's own pose estimate, a random walk away from the truth.

A legged robot's odometry (leg kinematics + IMU) integrates its motion with small errors, so the
estimate drifts: position error grows with the distance walked, heading error with the distance
and with time (gyro bias). :class:`OdometryDrift` models that as a seeded random walk on the
*increments*: every update takes the true motion since the last update (in the base frame at the
previous pose), adds zero-mean Gaussian noise whose variance grows linearly with the distance
(``position_rw``, ``yaw_rw_per_m``) and the elapsed time (``yaw_rw_per_s``), and composes the
noisy increment onto the estimate. A heading error therefore turns every later step, as on a
real robot. With every rate 0 the estimate IS the truth (returned exactly, for debugging).

Frames: 2D poses ``(x, y, yaw)`` of the base frame in the world (odometry frame = world frame at
reset), metres and radians. Used by the response plant and the physics plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle


@dataclass(frozen=True, kw_only=True)
class OdometryDriftConfig:
    """Random-walk rates of the odometry error (all 0: no drift).

    ``position_rw``: std (m) of the position error added per sqrt(metre walked), per base axis.
    ``yaw_rw_per_m``: std (rad) of the heading error per sqrt(metre walked).
    ``yaw_rw_per_s``: std (rad) of the heading error per sqrt(second) (gyro bias random walk).
    ``yaw_bias_per_m``: a steady heading error (rad, signed) per metre walked (a biased gait
    odometry; the fault suite's ``odometry-drift``).
    ``seed``: seed of the noise; every :meth:`OdometryDrift.reset` restarts it.
    """

    position_rw: float = 0.0
    yaw_rw_per_m: float = 0.0
    yaw_rw_per_s: float = 0.0
    yaw_bias_per_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("position_rw", "yaw_rw_per_m", "yaw_rw_per_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"odometry {name} must be a finite number >= 0, got {value}")
        if not math.isfinite(self.yaw_bias_per_m):
            raise ConfigError(f"odometry yaw_bias_per_m must be finite, got {self.yaw_bias_per_m}")

    @property
    def enabled(self) -> bool:
        """Whether the estimate drifts at all."""
        rates = (self.position_rw, self.yaw_rw_per_m, self.yaw_rw_per_s, self.yaw_bias_per_m)
        return any(rate != 0 for rate in rates)


def relative_pose2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` in the frame of pose ``a`` (both (x, y, yaw) in one frame): ``a^-1 * b``."""
    dx, dy = float(b[0] - a[0]), float(b[1] - a[1])
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(float(b[2] - a[2]))])


def compose_pose2d(a: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Pose ``a * delta``: ``delta`` (x, y, yaw in ``a``'s frame) applied from pose ``a``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [
            float(a[0] + c * delta[0] - s * delta[1]),
            float(a[1] + s * delta[0] + c * delta[1]),
            wrap_angle(float(a[2] + delta[2])),
        ]
    )


class OdometryDrift:
    """A drifting estimate of a true 2D pose (see the module doc); seeded, deterministic."""

    def __init__(self, config: OdometryDriftConfig | None = None) -> None:
        self.config = config or OdometryDriftConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._truth = np.zeros(3)
        self._estimate = np.zeros(3)

    def reset(self, true_pose2d: np.ndarray) -> np.ndarray:
        """Start at the truth (the odometry origin); the noise restarts from the seed."""
        self._rng = np.random.default_rng(self.config.seed)
        self._truth = np.asarray(true_pose2d, dtype=np.float64).copy()
        self._estimate = self._truth.copy()
        return self.estimate

    @property
    def estimate(self) -> np.ndarray:
        """The current estimate (x, y, yaw)."""
        return self._estimate.copy()

    def update(self, true_pose2d: np.ndarray, dt: float) -> np.ndarray:
        """The robot moved to ``true_pose2d`` over ``dt`` seconds; returns the new estimate."""
        truth = np.asarray(true_pose2d, dtype=np.float64)
        if not self.config.enabled:
            self._truth = truth.copy()
            self._estimate = truth.copy()
            return self.estimate
        cfg = self.config
        delta = relative_pose2d(self._truth, truth)
        dist = math.hypot(delta[0], delta[1])
        noise = self._rng.standard_normal(3)
        delta[:2] += cfg.position_rw * math.sqrt(dist) * noise[:2]
        yaw_var = cfg.yaw_rw_per_m**2 * dist + cfg.yaw_rw_per_s**2 * max(dt, 0.0)
        delta[2] += math.sqrt(yaw_var) * noise[2] + cfg.yaw_bias_per_m * dist
        self._estimate = compose_pose2d(self._estimate, delta)
        self._truth = truth.copy()
        return self.estimate


__all__ = ["OdometryDrift", "OdometryDriftConfig", "compose_pose2d", "relative_pose2d"]
