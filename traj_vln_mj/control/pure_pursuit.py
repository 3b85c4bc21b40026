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
toward it (rotate to heading). The request is done within ``reach_tolerance_m`` of the last
waypoint; with a believed profile the controller stops early enough that the predicted coast
(:class:`~traj_vln_mj.control.coast.CoastPredictor`, fed with what :meth:`sent` reports) ends on
the waypoint. Turn requests turn in place, stopping in time for the predicted latency and coast
(:func:`turn_in_time`). A stop or turn that came to rest off target is corrected once the robot
stands (:class:`PathController`).

Frames and units: odometry-frame poses ``(x, y, yaw)`` (m, rad); twists in the base frame now
(m/s, rad/s).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from traj_vln_mj.control.coast import CoastPredictor
from traj_vln_mj.control.controller import ControlInput, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.follower_controller import turn_tolerance
from traj_vln_mj.control.response import ResponseProfile
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle


@dataclass(frozen=True, kw_only=True)
class PurePursuitConfig:
    """Settings of :class:`PurePursuitController` (m, s, rad; Nav2's RPP defaults where it has
    them: lookahead time 1.5 s, lookahead 0.3-0.9 m, min radius 0.9 m, approach 0.6 m, rotate to
    heading above 0.785 rad)."""

    rate_hz: float = 10.0
    max_vx: float = 0.5
    max_wz: float = 0.8
    lookahead_time_s: float = 1.5
    min_lookahead_m: float = 0.3
    max_lookahead_m: float = 0.9
    #: Curvature regulation: arcs tighter than this radius (m) are driven slower.
    min_radius_m: float = 0.9
    #: Proximity regulation: slow down over the last this many metres of the path.
    approach_distance_m: float = 0.6
    #: Slowest linear speed while moving (m/s) without a believed profile.
    min_speed: float = 0.05
    #: With a believed profile the slowest speed is this times its dead band (m/s and rad/s).
    dead_band_margin: float = 1.3
    #: Turn in place toward the lookahead point while it is more than this far off (rad).
    rotate_to_heading_rad: float = 0.785
    #: Yaw-rate gain of turning in place (rad/s per rad of error).
    heading_gain: float = 2.0
    reach_tolerance_m: float = 0.05
    turn_tolerance_rad: float = math.radians(0.5)
    #: Walks or turns again after the robot came to rest off target, at most this often.
    max_corrections: int = 5

    def __post_init__(self) -> None:
        if self.max_corrections < 0:
            raise ConfigError(
                f"pure-pursuit max_corrections must be >= 0, got {self.max_corrections}"
            )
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


def polyline_lengths(path_xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length (m) at each vertex of an (N, 2) polyline (0 first)."""
    seg = np.linalg.norm(np.diff(path_xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def nearest_arc_length(path_xy: np.ndarray, xy: np.ndarray, from_s: float) -> float:
    """Arc length (m) of the point of the polyline nearest ``xy``, not before ``from_s``."""
    cum = polyline_lengths(path_xy)
    best_s, best_d = from_s, math.inf
    for i in range(len(path_xy) - 1):
        a, b = path_xy[i], path_xy[i + 1]
        length = cum[i + 1] - cum[i]
        if cum[i + 1] < from_s or length < 1e-12:
            continue
        u = float(np.clip((xy - a) @ (b - a) / length**2, 0.0, 1.0))
        s = max(from_s, cum[i] + u * length)
        point = point_at(path_xy, s)
        d = float(np.linalg.norm(point - xy))
        if d < best_d - 1e-12:
            best_s, best_d = s, d
    return best_s


def point_at(path_xy: np.ndarray, s: float) -> np.ndarray:
    """The polyline's point at arc length ``s`` (m; clipped at the start, extended along the
    last segment beyond the end, as Nav2 extrapolates the path for the lookahead)."""
    cum = polyline_lengths(path_xy)
    if s >= cum[-1]:
        last = path_xy[-1] - path_xy[-2]
        norm = float(np.linalg.norm(last))
        extra = (s - cum[-1]) * last / norm if norm > 1e-9 else np.zeros(2)
        return path_xy[-1] + extra
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(path_xy) - 2))
    length = cum[i + 1] - cum[i]
    u = 0.0 if length < 1e-12 else (s - cum[i]) / length
    return path_xy[i] + u * (path_xy[i + 1] - path_xy[i])


def to_base(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``xy`` (odometry frame) in the base frame of ``pose`` (x, y, yaw)."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    dx, dy = float(xy[0] - pose[0]), float(xy[1] - pose[1])
    return np.array([c * dx + s * dy, -s * dx + c * dy])


def scale_to_rest(
    twist: Twist,
    rest: Callable[[Twist | None], float],
    goal: float,
    scaled: Callable[[Twist, float], Twist],
    *,
    stop_margin: float,
) -> Twist | None:
    """``twist`` when the robot sending it once more comes to rest before ``goal`` (``rest``:
    the predicted along-track rest distance after sending a twist, None: nothing more); None
    when resting now already comes within ``stop_margin`` of it; else the twist scaled (by
    bisection, ``scaled(twist, k)``, k in [0, 1]) whose predicted rest is ``goal``."""
    if rest(twist) <= goal:
        return twist
    if rest(None) >= goal - stop_margin:
        return None
    lo, hi = 0.0, 1.0
    for _ in range(6):
        mid = 0.5 * (lo + hi)
        if rest(scaled(twist, mid)) > goal:
            hi = mid
        else:
            lo = mid
    return scaled(twist, lo)


def turn_in_time(
    yaw: float,
    target_yaw: float,
    *,
    max_wz: float,
    min_wz: float,
    gain: float,
    dt: float,
    tolerance: float,
    predictor: CoastPredictor | None,
) -> Twist | None:
    """One period of a turn in place toward odometry yaw ``target_yaw`` (rad): None within
    ``tolerance`` or when the predicted coast (``predictor``: the believed latency and stop)
    already carries the robot there; else the yaw rate ``gain * error`` in ``[min_wz, max_wz]``,
    never overshooting within one period, lowered so the predicted rest lands on the target."""
    err = wrap_angle(target_yaw - yaw)
    if abs(err) <= tolerance:
        return None
    sign = 1.0 if err >= 0 else -1.0
    rate = min(max_wz, max(min_wz, gain * abs(err)))
    if predictor is None:
        rate = min(rate, abs(err) / dt)
    twist = Twist(0.0, 0.0, sign * rate)
    if predictor is None:
        return twist

    def rest(t: Twist | None) -> float:
        return sign * float(predictor.rest_after(t, dt)[2])

    return scale_to_rest(
        twist,
        rest,
        abs(err),
        lambda t, k: Twist(0.0, 0.0, t.wz * k),
        stop_margin=0.2 * tolerance,
    )


class PathSettings(Protocol):
    """The settings a :class:`PathController` reads from its subclass's config."""

    @property
    def reach_tolerance_m(self) -> float: ...
    @property
    def max_corrections(self) -> int: ...
    @property
    def dead_band_margin(self) -> float: ...


class PathController(ABC):
    """What pure pursuit and the MPC share: the request, the believed response fed with what
    :meth:`sent` reports, and the finish of a stop or turn.

    A subclass gives :meth:`_path_command` (the twist along ``self._path`` from the pose, None:
    stop now) and :meth:`_turn_command`. When one says stop, with a believed profile and a plan
    that stops at its end (or a turn), the controller holds still (zero twists) until the loop
    says the robot stands (``ControlInput.settled``), then walks or turns again if it came to
    rest off target (the last waypoint farther than ``reach_tolerance_m``; a turn more than half
    the accepted max(2 deg, 5 %) off), at most ``max_corrections`` times and none once the body
    touched something (``ControlInput.contacts`` grew); else the request is done (None).
    """

    dt: float

    def __init__(self, profile: ResponseProfile | None, settings: PathSettings) -> None:
        self.profile = profile
        self.predictor = CoastPredictor(profile) if profile is not None else None
        band_w = profile.command.dead_band_yaw if profile is not None else 0.0
        #: Slowest yaw rate (rad/s) that turns the believed robot.
        self.min_wz = settings.dead_band_margin * band_w
        self._reach = settings.reach_tolerance_m
        self._max_corrections = settings.max_corrections
        self._path: np.ndarray | None = None
        self._turn: TurnRequest | None = None
        self._stop_at_end = True
        self._s = 0.0
        self._holding = False
        self._corrections = 0
        self._contacts: int | None = None

    def reset(self) -> None:
        """No request; the believed robot stands."""
        self._path, self._turn, self._s, self._holding = None, None, 0.0, False
        if self.predictor is not None:
            self.predictor.reset()

    def _new_request(self) -> None:
        self._s, self._holding, self._corrections, self._contacts = 0.0, False, 0, None

    def set_plan(self, plan: Plan) -> None:
        """Follow the capture position -> ``plan.odom_waypoints`` polyline (none: stand)."""
        pts = np.asarray(plan.odom_waypoints, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        start = np.asarray(plan.capture_odom_pose, dtype=np.float64)[:2]
        self._path = np.vstack([start, pts]) if len(pts) else None
        self._turn, self._stop_at_end = None, plan.stop_at_end
        self._new_request()

    def request_turn(self, turn: TurnRequest) -> None:
        """Turn in place to ``turn.target_yaw_rad``."""
        self._path, self._turn = None, turn
        self._new_request()

    def sent(self, twist: Twist | None, dt: float) -> None:
        """Keep the believed response in step with what went out."""
        if self.predictor is not None:
            self.predictor.observe(twist, dt)

    def step(self, state: ControlInput) -> Twist | None:
        """One period: a twist, a zero twist while holding still, or None when done."""
        pose = np.asarray(state.odom_pose, dtype=np.float64)
        if self._path is None and self._turn is None:
            return None
        if self._contacts is None:
            self._contacts = state.contacts
        if self._holding:
            if not state.settled:
                return Twist()
            self._holding = False
            touched = state.contacts > self._contacts
            if not self._off_target(pose) or touched or self._corrections >= self._max_corrections:
                self._finish()
                return None
            self._corrections += 1
        if self._turn is not None:
            twist = self._turn_command(pose, self._turn.target_yaw_rad)
        else:
            twist = self._path_command(pose)
        if twist is not None:
            return twist
        holds = self.predictor is not None and (self._turn is not None or self._stop_at_end)
        if not holds:
            self._finish()
            return None
        self._holding = True
        return Twist()

    def _finish(self) -> None:
        """The request is done: drop it."""
        self._path, self._turn = None, None

    def _off_target(self, pose: np.ndarray) -> bool:
        if self._turn is not None:
            err = wrap_angle(self._turn.target_yaw_rad - float(pose[2]))
            return abs(err) > turn_tolerance(self._turn.angle_rad)
        if self._path is None:
            return False
        return float(np.linalg.norm(self._path[-1] - pose[:2])) > self._reach

    @abstractmethod
    def _path_command(self, pose: np.ndarray) -> Twist | None:
        """The twist toward the plan from odometry ``pose``; None when it is reached."""

    @abstractmethod
    def _turn_command(self, pose: np.ndarray, target_yaw: float) -> Twist | None:
        """The in-place turn toward odometry yaw ``target_yaw``; None when it is reached."""

    def _stop_in_time(self, twist: Twist, goal_base: np.ndarray) -> Twist | None:
        """With a believed profile: ``twist`` lowered (or None) so the predicted rest ends on the
        last waypoint (along-track, base frame now)."""
        predictor = self.predictor
        remaining = float(np.linalg.norm(goal_base))
        if predictor is None or twist.vx <= 0 or not self._stop_at_end:
            return twist
        along = goal_base / remaining

        def rest(t: Twist | None) -> float:
            return float(predictor.rest_after(t, self.dt)[:2] @ along)

        return scale_to_rest(
            twist,
            rest,
            remaining,
            lambda t, k: Twist(t.vx * k, t.vy * k, t.wz),
            stop_margin=0.01,
        )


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
        self._speed = 0.0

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
        if self._path is None:
            return None
        goal_base = to_base(pose, self._path[-1])
        if float(np.linalg.norm(goal_base)) <= self.config.reach_tolerance_m:
            return None
        return self._stop_in_time(self._pursue(pose), goal_base)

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
        wz = speed * kappa
        if abs(wz) > cfg.max_wz:
            wz = math.copysign(cfg.max_wz, wz)
            speed = max(self.min_speed, min(speed, cfg.max_wz / abs(kappa)))
        return Twist(speed, 0.0, wz)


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
    "PathController",
    "PurePursuitConfig",
    "PurePursuitController",
    "nearest_arc_length",
    "point_at",
    "regulated_speed",
    "scale_to_rest",
    "turn_in_time",
]
