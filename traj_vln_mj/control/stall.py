"""The robot is commanded to move but does not: :class:`StallDetector` (pure, no clock of its own).

A stall: for ``window_s`` seconds every command asked for motion (``hypot(vx, vy)`` above the
linear dead band, or ``|wz|`` above the yaw dead band) while odometry moved less than
``min_distance_m`` and turned less than ``min_turn_rad`` from the window's start to its end (net:
a walking body sways in place). A command counts only once it has been
in force longer than the controller's latency plus its gait start hold (the believed response
profile's ``latency_s + start_hold_s``): a robot that has not started yet is not stalled.

The episode loop feeds it every control period (``observe(t, twist, pose2d)``, ``t`` in the
plant's seconds, the twist base-frame m/s and rad/s, the pose ``(x, y, yaw)`` in the odometry
frame); on a stall it calls ``Plant.stop()`` and ends the call; :data:`MAX_STALLS` stalls end the
episode as ``stalled``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle

if TYPE_CHECKING:  # response imports this module
    from traj_vln_mj.control.response import ResponseProfile

#: Stalls in one episode that end it (Termination ``stalled``).
MAX_STALLS = 3


@dataclass(frozen=True, kw_only=True)
class StallConfig:
    """When commanded motion without odometry motion is a stall (metres, radians, seconds, m/s,
    rad/s); ``dead_band_linear`` / ``dead_band_yaw``, ``latency_s`` and ``start_hold_s`` are the
    believed response profile's (:class:`~traj_vln_mj.control.response.CommandResponse`)."""

    window_s: float = 1.0
    min_distance_m: float = 0.03
    min_turn_rad: float = math.radians(2.0)
    dead_band_linear: float = 0.19
    dead_band_yaw: float = 0.15
    latency_s: float = 0.15
    start_hold_s: float = 0.35

    def __post_init__(self) -> None:
        for name in ("window_s", "min_distance_m", "min_turn_rad"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"stall {name} must be > 0, got {getattr(self, name)}")
        for name in ("dead_band_linear", "dead_band_yaw", "latency_s", "start_hold_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"stall {name} must be >= 0, got {getattr(self, name)}")

    @classmethod
    def from_profile(
        cls, profile: ResponseProfile | None = None, **overrides: float
    ) -> StallConfig:
        """From a :class:`~traj_vln_mj.control.response.ResponseProfile` (default: the shipped
        one, ``assets/g1/response.toml``)."""
        if profile is None:
            profile = load_response_profile()
        c = profile.command
        values = {
            "dead_band_linear": c.dead_band_linear,
            "dead_band_yaw": c.dead_band_yaw,
            "latency_s": c.latency_s,
            "start_hold_s": c.start_hold_s,
        }
        values.update(overrides)
        return cls(**values)

    @property
    def grace_s(self) -> float:
        """Seconds a moving command must be in force before it counts (latency + start hold)."""
        return self.latency_s + self.start_hold_s


def commands_motion(twist: Twist, config: StallConfig) -> bool:
    """True when ``twist`` is above the dead band (the controller would walk)."""
    return (
        math.hypot(twist.vx, twist.vy) > config.dead_band_linear
        or abs(twist.wz) > config.dead_band_yaw
    )


class StallDetector:
    """Counts stalls over one episode (see the module docstring). Not thread-safe."""

    def __init__(self, config: StallConfig | None = None) -> None:
        self.config = config or StallConfig()
        self.stalls = 0
        self.reset_call()

    def reset_call(self) -> None:
        """Forget the samples (a new call, or after a stop): the window starts again."""
        self._moving_since: float | None = None
        self._samples: deque[tuple[float, np.ndarray]] = deque()

    def observe(self, t: float, twist: Twist, pose2d: np.ndarray) -> bool:
        """One control period: ``twist`` was commanded at ``t`` and odometry is ``pose2d`` now.
        True on a stall (counted in :attr:`stalls`; the window starts again)."""
        cfg = self.config
        if not commands_motion(twist, cfg):
            self.reset_call()
            return False
        if self._moving_since is None:
            self._moving_since = t
        if t - self._moving_since < cfg.grace_s:
            return False
        pose = np.asarray(pose2d, dtype=np.float64)
        self._samples.append((t, pose))
        # keep the newest sample at least a window old (and everything after it)
        while len(self._samples) > 1 and t - self._samples[1][0] >= cfg.window_s - 1e-9:
            self._samples.popleft()
        t0, p0 = self._samples[0]
        if t - t0 < cfg.window_s - 1e-9:
            return False
        # the NET motion over the window, not the largest excursion in it: a legged body pushing
        # against an obstacle sways (the physics plant's G1 at the fault suite's box: 0.09 m and
        # 7 deg median largest excursion in a 1 s window, 0.017 m net) while getting nowhere
        moved = float(np.hypot(*(pose[:2] - p0[:2])))
        turned = abs(wrap_angle(float(pose[2] - p0[2])))
        if moved < cfg.min_distance_m and turned < cfg.min_turn_rad:
            self.stalls += 1
            self.reset_call()
            return True
        return False

    @property
    def exhausted(self) -> bool:
        """True once :data:`MAX_STALLS` stalls happened (the episode ends as ``stalled``)."""
        return self.stalls >= MAX_STALLS


__all__ = ["MAX_STALLS", "StallConfig", "StallDetector", "commands_motion"]
