"""Regulated pure pursuit (``--controller pure-pursuit``): Nav2's RPP for the G1.

The plan is a polyline in the odometry frame: the capture-time position, then the plan's
``odom_waypoints``. Each control period the controller finds the point of the path nearest the
robot (never behind the last one found) and the lookahead point ``L`` further along it; ``L`` is
the speed commanded last times ``lookahead_time_s``, clipped to ``[min_lookahead_m,
max_lookahead_m]``; beyond the end the path goes on along its last segment (so the robot arrives
heading along it, and a small lateral offset near the end asks for no sharp turn). The arc
through the lookahead point has curvature ``kappa = 2 y / L^2`` (``y``: its lateral offset in the
base frame).
The linear speed is ``max_vx``, regulated down

- on tight arcs: times ``r / min_radius_m`` when the arc's radius ``r = 1 / |kappa|`` is smaller;
- near the end: times ``d / approach_distance_m`` within ``approach_distance_m`` of the last
  waypoint (``d``: the path distance left);

and never below the minimum effective speed: ``min_speed`` or, with a believed response profile,
``dead_band_margin`` times its ``dead_band_linear`` (slower commands do not move the real G1). The
yaw rate is ``v kappa``, clipped to ``max_wz`` (the speed is then lowered to keep the arc). While
the lookahead point is more than ``rotate_to_heading_rad`` off the heading the robot turns in place
toward it (rotate to heading).

With a believed profile (the G1 acts ``latency_s`` late and lags its commands) the controller

- pursues from the pose the robot will have when this command takes effect: the odometry pose
  moved by what the commands in flight do over the believed latency (``predict_latency``);
- commands the yaw rate that realises the arc with the believed tracking gains, ``wz = v kappa
  gain_vx / gain_wz`` (``model_gains``: the G1 realises 0.8 of a speed and 0.9 of a yaw rate);
- realises yaw rates inside the believed yaw dead band on average (``modulate_yaw``,
  :class:`DeadBandModulator`): a gentle arc would otherwise be driven straight;
- stops early enough that the predicted coast
  (:class:`~traj_vln_mj.control.coast.CoastPredictor`, fed with what :meth:`sent` reports) ends on
  the line through the last waypoint across the path's final direction.

A walk is done within ``reach_tolerance_m`` of the last waypoint or once the robot is past that
line (a unicycle passing beside the waypoint would otherwise circle back to it). Turn requests
turn in place, stopping in time for the predicted latency and coast (:func:`turn_in_time`). A
stop or turn that came to rest off target is corrected once the robot stands
(:class:`PathController`: a stop by walking straight back to the waypoint, a turn by predicted,
then timed turns).

Defaults differ from Nav2's where the G1's lag asks for it: a lookahead of 1.0 s (0.3-0.6 m,
Nav2 1.5 s, 0.3-0.9 m) and rotate to heading above 0.3 rad (Nav2 0.785): a long lookahead or a
walk started 40 deg off the path sweeps wide arcs while the robot answers 0.5 s late, and the G1
turns in place cheaply.

Frames and units: odometry-frame poses ``(x, y, yaw)`` (m, rad); twists in the base frame now
(m/s, rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.path_controller import (
    PathController,
    flipped,
    nearest_arc_length,
    point_at,
    polyline_lengths,
    to_base,
    turn_in_time,
)
from traj_vln_mj.control.response import ResponseProfile
from traj_vln_mj.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class PurePursuitConfig:
    """Settings of :class:`PurePursuitController` (m, s, rad; Nav2's RPP defaults where the G1's
    lag does not ask otherwise: min radius 0.9 m, approach 0.6 m, min lookahead 0.3 m; lookahead
    time 1.0 s and max lookahead 0.6 m (Nav2: 1.5 s, 0.9 m), rotate to heading above 0.3 rad
    (Nav2: 0.785); see the module doc)."""

    rate_hz: float = 10.0
    max_vx: float = 0.5
    max_wz: float = 0.8
    lookahead_time_s: float = 1.0
    min_lookahead_m: float = 0.3
    max_lookahead_m: float = 0.6
    #: Curvature regulation: arcs tighter than this radius (m) are driven slower.
    min_radius_m: float = 0.9
    #: Proximity regulation: slow down over the last this many metres of the path.
    approach_distance_m: float = 0.6
    #: Slowest linear speed while moving (m/s) without a believed profile.
    min_speed: float = 0.05
    #: With a believed profile the slowest speed is this times its dead band (m/s and rad/s).
    dead_band_margin: float = 1.3
    #: Turn in place toward the lookahead point while it is more than this far off (rad).
    rotate_to_heading_rad: float = 0.3
    #: Yaw-rate gain of turning in place (rad/s per rad of error).
    heading_gain: float = 2.0
    #: With a believed profile: pursue from the pose the robot will have when this command takes
    #: effect (the commands in flight over the believed latency), not from the pose now.
    predict_latency: bool = True
    #: With a believed profile: command the yaw rate that realises the arc with its tracking
    #: gains (``wz = v kappa gain_vx / gain_wz``).
    model_gains: bool = True
    #: With a believed profile: yaw rates inside its dead band are realised on average by
    #: periods at +-(margin x dead band) (:class:`DeadBandModulator`).
    modulate_yaw: bool = True
    #: A walk ends within this (m) of the last waypoint, or once the robot is past the line
    #: through it across the path's final direction.
    reach_tolerance_m: float = 0.05
    #: A robot that came to rest farther than this (m) from the last waypoint walks to it again
    #: (the follower accepts 0.15 m; a few centimetres walked from standing at the slowest
    #: effective speed overshoot about as far).
    correct_beyond_m: float = 0.10
    turn_tolerance_rad: float = math.radians(0.5)
    #: Walks or turns again after the robot came to rest off target, at most this often.
    max_corrections: int = 5
    #: Twists at most per walk, turn or correction (then it stops and is judged at rest).
    max_steps: int = 200
    #: A turn is judged once its heading stayed steady this long (s), waiting at most
    #: ``heading_wait_s``.
    heading_hold_s: float = 0.5
    heading_wait_s: float = 4.0

    def __post_init__(self) -> None:
        for name in ("max_corrections", "max_steps", "heading_hold_s", "heading_wait_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"pure-pursuit {name} must be >= 0, got {getattr(self, name)}")
        positive = (
            "rate_hz",
            "max_vx",
            "max_wz",
            "lookahead_time_s",
            "min_lookahead_m",
            "min_radius_m",
            "approach_distance_m",
            "heading_gain",
            "reach_tolerance_m",
            "correct_beyond_m",
            "turn_tolerance_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"pure-pursuit {name} must be a finite number > 0, got {value}")
        if self.max_lookahead_m < self.min_lookahead_m:
            raise ConfigError("pure-pursuit needs max_lookahead_m >= min_lookahead_m")
        if not 0 <= self.min_speed <= self.max_vx or self.dead_band_margin < 1:
            raise ConfigError("pure-pursuit needs 0 <= min_speed <= max_vx, dead_band_margin >= 1")

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz


class DeadBandModulator:
    """Yaw rates inside the dead band, realised on average (rad/s).

    A commanded yaw rate slower than ``level`` (the slowest that turns the believed robot) would
    not turn it at all: a pure-pursuit arc that needs 0.1 rad/s would drive straight. Such a
    rate ``wz`` goes out as ``+-level`` in some periods and as itself in the others (the
    believed robot ignores it there; one whose dead band is lower than believed turns with it),
    choosing ``+-level`` whenever the angle asked for and not yet realised by the believed robot
    reaches half a period's worth at ``level`` (first-order sigma-delta: that residual stays
    within ``level * dt / 2``). Rates at or above ``level`` go out unchanged and clear it.
    """

    def __init__(self, level: float) -> None:
        self.level = level
        #: Angle (rad) asked for and not realised by the believed robot.
        self.residual = 0.0

    def reset(self) -> None:
        """Nothing owed."""
        self.residual = 0.0

    def __call__(self, wz: float, dt: float) -> float:
        """The yaw rate to send for one period of ``dt`` s when ``wz`` is asked for."""
        if self.level <= 0 or abs(wz) >= self.level:
            self.residual = 0.0
            return wz
        owed = self.residual + wz * dt
        if abs(owed) < 0.5 * self.level * dt:
            self.residual = owed
            return wz
        out = math.copysign(self.level, owed)
        self.residual = owed - out * dt
        return out


class PurePursuitController(PathController):
    """Regulated pure pursuit (see the module doc); implements
    :class:`~traj_vln_mj.control.controller.Controller`."""

    Config = PurePursuitConfig

    def __init__(
        self, config: PurePursuitConfig | None = None, *, profile: ResponseProfile | None = None
    ) -> None:
        self.config = config or PurePursuitConfig()
        cfg = self.config
        super().__init__(profile, cfg)
        self.dt = cfg.dt
        band_v = profile.command.dead_band_linear if profile is not None else 0.0
        #: Slowest linear speed (m/s) that moves the believed robot.
        self.min_speed = min(cfg.max_vx, max(cfg.min_speed, cfg.dead_band_margin * band_v))
        self.min_wz = min(cfg.max_wz, self.min_wz)
        #: Commanded yaw rate per commanded speed for a realised curvature of 1 (the believed
        #: tracking gains: the robot realises ``gain_wz * wz`` and ``gain_vx * vx``).
        self.curvature_scale = 1.0
        if profile is not None and cfg.model_gains:
            self.curvature_scale = profile.tracking.gain_vx / profile.tracking.gain_wz
        self.yaw_modulator = DeadBandModulator(self.min_wz if cfg.modulate_yaw else 0.0)
        self._speed = 0.0

    def _new_request(self) -> None:
        super()._new_request()
        self.yaw_modulator.reset()

    def sent(self, twist: Twist | None, dt: float) -> None:
        """Keep the believed response and the last speed (the lookahead's) in step."""
        self._speed = 0.0 if twist is None else math.hypot(twist.vx, twist.vy)
        super().sent(twist, dt)

    def _turn_command(self, pose: np.ndarray, target_yaw: float) -> Twist | None:
        cfg = self.config
        return turn_in_time(
            float(pose[2]),
            target_yaw,
            max_wz=cfg.max_wz,
            min_wz=self.min_wz,
            gain=cfg.heading_gain,
            dt=self.dt,
            tolerance=cfg.turn_tolerance_rad,
            predictor=self.predictor,
        )

    def _path_command(self, pose: np.ndarray) -> Twist | None:
        goal = self._goal_base(pose)
        if goal is None:
            return None
        ahead = self._arrival_pose(pose) if self.config.predict_latency else pose
        if not self._reverse:
            return self._stop_in_time(self._pursue(ahead), *goal)
        back = self._pursue(flipped(ahead))
        return self._stop_in_time(Twist(-back.vx, 0.0, back.wz), *goal)

    def _pursue(self, pose: np.ndarray) -> Twist:
        """The regulated pure-pursuit twist from ``pose`` along the current path."""
        cfg = self.config
        path = self._path
        if path is None:
            return Twist()
        self._s = nearest_arc_length(path, pose[:2], self._s)
        lookahead = float(
            np.clip(self._speed * cfg.lookahead_time_s, cfg.min_lookahead_m, cfg.max_lookahead_m)
        )
        target = to_base(pose, point_at(path, self._s + lookahead))
        dist = float(np.linalg.norm(target))
        bearing = math.atan2(target[1], target[0])
        if abs(bearing) > cfg.rotate_to_heading_rad or dist < 1e-9:
            rate = min(cfg.max_wz, max(self.min_wz, cfg.heading_gain * abs(bearing)))
            return Twist(0.0, 0.0, math.copysign(rate, bearing))
        kappa = 2.0 * target[1] / dist**2
        speed = regulated_speed(cfg, kappa, polyline_lengths(path)[-1] - self._s, self.min_speed)
        wz = speed * kappa * self.curvature_scale
        if abs(wz) > cfg.max_wz:
            wz = math.copysign(cfg.max_wz, wz)
            speed = max(self.min_speed, min(speed, cfg.max_wz / abs(kappa * self.curvature_scale)))
        return Twist(speed, 0.0, self.yaw_modulator(wz, self.dt))


def regulated_speed(
    config: PurePursuitConfig, kappa: float, remaining_m: float, min_speed: float
) -> float:
    """RPP's linear speed (m/s): ``max_vx`` lowered on arcs tighter than ``min_radius_m`` and
    within ``approach_distance_m`` of the end (``remaining_m`` of path left), at least
    ``min_speed``."""
    speed = config.max_vx
    if abs(kappa) > 1e-9 and 1.0 / abs(kappa) < config.min_radius_m:
        speed *= (1.0 / abs(kappa)) / config.min_radius_m
    if remaining_m < config.approach_distance_m:
        speed *= max(0.0, remaining_m) / config.approach_distance_m
    return float(np.clip(speed, min_speed, config.max_vx))


__all__ = [
    "DeadBandModulator",
    "PurePursuitConfig",
    "PurePursuitController",
    "regulated_speed",
]
