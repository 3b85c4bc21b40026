"""The real robot's base controller: follow waypoints, emit a clipped base twist.

This module is hardware-agnostic logic, the part a team deploys: it reads a planar base pose
``(x, y, yaw)`` (world or odometry frame, metres and radians) and emits a :class:`Twist` in the base
frame (``vx`` forward, ``vy`` left, ``wz`` counter-clockwise), clipped to the G1's limits, at a
fixed control rate. That twist is what the G1's high-level locomotion API takes
(``LocoClient.Move(vx, vy, vyaw)`` / ``SetVelocity``), so the simulated plant and a hardware backend
are interchangeable behind it. The follower targets the first unreached waypoint (near to far, as
the paper executes them). With lateral velocity (the G1 side-steps) it moves the base along the
straight segment to that waypoint, never beyond it, and passes an intermediate waypoint only
within ``pass_tolerance``: the executed path is the waypoints' polyline, with no corner cut at
a waypoint (a cut corner next to furniture is a collision). The last waypoint counts as reached
within ``reach_tolerance``. While it moves, the linear speed is at least ``min_speed``: the real
G1's locomotion controller ignores slower commands (its dead band, see the response plant), so a
follower that slows to any small speed near a waypoint stops short of it for good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle


@dataclass(frozen=True)
class Twist:
    """Base velocity command: ``vx``, ``vy`` in m/s (base frame), ``wz`` in rad/s."""

    vx: float = 0.0
    vy: float = 0.0
    wz: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        """(vx, vy, wz), the argument order of ``LocoClient.Move``."""
        return (self.vx, self.vy, self.wz)


@dataclass(frozen=True, kw_only=True)
class FollowerConfig:
    """Limits and gains of the waypoint follower (G1 defaults: 0.5 m/s, 0.8 rad/s)."""

    rate_hz: float = 10.0
    max_vx: float = 0.5
    min_vx: float = 0.0
    max_vy: float = 0.3
    max_wz: float = 0.8
    #: Slowest linear speed (m/s) commanded while moving: clear above the G1's dead band (0.08
    #: and 0.12 m/s do not move it, 0.20 does; the profile's range tops out at 0.20); a final
    #: period may overshoot by min_speed * dt / 2.
    min_speed: float = 0.25
    reach_tolerance: float = 0.15
    #: An intermediate waypoint counts as passed within this distance (m); small, so the robot
    #: turns at the waypoint instead of cutting the corner toward the next one, but more than the
    #: overshoot of one period at min_speed (min_speed * dt / 2 = 12.5 mm), or a waypoint just
    #: ahead is overshot and turned back to for good.
    pass_tolerance: float = 0.015
    heading_gain: float = 2.0
    lateral_gain: float = 1.0
    #: Turn in place (vx = 0) while the target is more than this far off the heading (radians).
    turn_in_place: float = math.radians(40.0)
    #: Use lateral velocity to correct small offsets (the G1 can side-step).
    use_lateral: bool = True
    turn_tolerance: float = math.radians(1.0)

    def __post_init__(self) -> None:
        for name in ("rate_hz", "max_vx", "max_wz", "reach_tolerance", "pass_tolerance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"follower {name} must be > 0, got {getattr(self, name)}")
        if self.max_vy < 0 or self.min_vx < 0 or self.min_vx > self.max_vx:
            raise ConfigError("follower needs 0 <= min_vx <= max_vx and max_vy >= 0")
        if not 0 <= self.min_speed <= self.max_vx:
            raise ConfigError(
                f"follower min_speed must be in [0, max_vx={self.max_vx}], got {self.min_speed}"
            )

    @property
    def dt(self) -> float:
        """Control period (seconds)."""
        return 1.0 / self.rate_hz

    def clip(self, vx: float, vy: float, wz: float) -> Twist:
        """Clip a command to the configured limits."""
        return Twist(
            float(np.clip(vx, -self.max_vx, self.max_vx)),
            float(np.clip(vy, -self.max_vy, self.max_vy)),
            float(np.clip(wz, -self.max_wz, self.max_wz)),
        )


def turn_twist(yaw: float, target_yaw: float, config: FollowerConfig) -> Twist | None:
    """Twist that turns in place toward ``target_yaw``; None once within ``turn_tolerance``."""
    err = wrap_angle(target_yaw - yaw)
    if abs(err) <= config.turn_tolerance:
        return None
    # do not overshoot within one control period
    wz = math.copysign(min(config.max_wz, abs(err) / config.dt), err)
    return config.clip(0.0, 0.0, wz)


class WaypointFollower:
    """Follow (N, 2) waypoints in the pose's frame, nearest first; emits a :class:`Twist`."""

    def __init__(self, config: FollowerConfig | None = None) -> None:
        self.config = config or FollowerConfig()
        self._waypoints = np.zeros((0, 2))
        self._next = 0

    def set_waypoints(self, waypoints_xy: np.ndarray) -> None:
        """New plan: (N, 2) points, same frame as the poses given to :meth:`step`."""
        pts = np.asarray(waypoints_xy, dtype=np.float64).reshape(-1, 2)
        self._waypoints = pts[np.all(np.isfinite(pts), axis=1)]
        self._next = 0

    @property
    def waypoints(self) -> np.ndarray:
        """The current plan's waypoints (N, 2)."""
        return self._waypoints

    @property
    def reached(self) -> int:
        """How many waypoints of the current plan were reached."""
        return self._next

    @property
    def done(self) -> bool:
        """True once every waypoint was reached (or the plan is empty)."""
        return self._next >= len(self._waypoints)

    def step(self, pose2d: np.ndarray) -> Twist | None:
        """One control step from pose ``(x, y, yaw)``; None when the plan is finished."""
        x, y, yaw = (float(v) for v in pose2d)
        cfg = self.config
        while not self.done:
            dx, dy = self._waypoints[self._next] - (x, y)
            last = self._next == len(self._waypoints) - 1
            if math.hypot(dx, dy) > (cfg.reach_tolerance if last else cfg.pass_tolerance):
                break
            self._next += 1
        if self.done:
            return None
        dx, dy = self._waypoints[self._next] - (x, y)
        # target in the base frame
        c, s = math.cos(yaw), math.sin(yaw)
        fx, fy = c * dx + s * dy, -s * dx + c * dy
        dist = math.hypot(fx, fy)
        bearing = math.atan2(fy, fx)
        wz = cfg.heading_gain * bearing
        if abs(bearing) > cfg.turn_in_place:
            return cfg.clip(0.0, 0.0, wz)
        if cfg.use_lateral and cfg.max_vy > 0:
            # straight at the waypoint: base velocity along the segment, both components scaled
            # together to the limits (the direction is kept), one period never overshoots it
            speed = min(cfg.max_vx, max(cfg.min_speed, dist / cfg.dt))
            vx, vy = speed * fx / dist, speed * fy / dist
            scale = min(1.0, cfg.max_vx / max(abs(vx), 1e-12), cfg.max_vy / max(abs(vy), 1e-12))
            return cfg.clip(vx * scale, vy * scale, wz)
        # slow down near the target so one period never overshoots it
        vx = min(cfg.max_vx, dist / cfg.dt) * max(0.0, math.cos(bearing))
        vx = max(vx, cfg.min_vx, cfg.min_speed if vx > 0 else 0.0)
        vy = cfg.lateral_gain * fy if cfg.use_lateral else 0.0
        vy = float(np.clip(vy, -dist / cfg.dt, dist / cfg.dt))
        return cfg.clip(vx, vy, wz)
