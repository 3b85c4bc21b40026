"""What the path controllers (pure pursuit, the MPC) share: the plan as a polyline, the
coast-aware stop and turn, and the finish of a walk or turn (:class:`PathController`).

The plan is a polyline in the odometry frame: the capture-time position, then the plan's
``odom_waypoints`` (:func:`polyline_lengths`, :func:`nearest_arc_length`, :func:`point_at`:
arc-length geometry; beyond the end the path goes on along its last segment). A subclass gives
the twist along it (:meth:`PathController._path_command`) and the in-place turn
(:meth:`PathController._turn_command`, usually :func:`turn_in_time`); the base keeps the believed
response (:class:`~traj_vln_mj.control.coast.CoastPredictor`, fed with what ``sent`` reports),
ends a walk on the line through the last waypoint across the path's final direction, stops in
time for the predicted coast (:func:`scale_to_rest`), and corrects a stop or turn that came to
rest off target (see :class:`PathController`). A team's own controller may reuse these.

Frames and units: odometry-frame poses ``(x, y, yaw)`` (m, rad); twists in the base frame now
(m/s, rad/s).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from enum import Enum
from typing import Protocol

import numpy as np

from traj_vln_mj.control.coast import CoastPredictor
from traj_vln_mj.control.controller import ControlInput, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.follower_controller import turn_tolerance
from traj_vln_mj.control.response import ResponseProfile, integrate_pose2d
from traj_vln_mj.control.settle import heading_steady
from traj_vln_mj.geometry import wrap_angle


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
    def correct_beyond_m(self) -> float: ...
    @property
    def max_corrections(self) -> int: ...
    @property
    def dead_band_margin(self) -> float: ...
    @property
    def max_steps(self) -> int: ...
    @property
    def heading_hold_s(self) -> float: ...
    @property
    def heading_wait_s(self) -> float: ...


def final_direction(path_xy: np.ndarray) -> np.ndarray:
    """Unit direction (odometry frame) of the polyline's last segment of non-zero length."""
    for i in range(len(path_xy) - 1, 0, -1):
        step = path_xy[i] - path_xy[i - 1]
        norm = float(np.linalg.norm(step))
        if norm > 1e-9:
            return step / norm
    return np.array([1.0, 0.0])


def flipped(pose: np.ndarray) -> np.ndarray:
    """``pose`` (x, y, yaw) turned about by pi: a walk backward is a walk forward of the flipped
    pose with ``vx`` negated (the yaw rate is the same)."""
    return np.array([pose[0], pose[1], wrap_angle(float(pose[2]) + math.pi)])


def pulse_periods(angle: float, rate: float, gain: float, dt: float) -> int:
    """Periods of a timed turn at ``rate`` (rad/s) that turn ``angle`` (rad) when the robot
    turns ``gain`` times what is commanded (at least one)."""
    return max(1, round(abs(angle) / (gain * rate * dt)))


def observed_gain(gain: float, commanded: float, change: float) -> float:
    """The next timed turn's gain after one that commanded ``commanded`` (rad, signed) turned
    the settled heading by ``change``: their ratio, within [0.5, 2] times ``gain`` and [0.3, 1.5]
    (a pulse the dead band or the gait start swallowed doubles the next one)."""
    ratio = change / commanded if abs(commanded) > 1e-12 else gain
    return float(np.clip(ratio, max(0.3, 0.5 * gain), min(1.5, 2.0 * gain)))


class _Phase(Enum):
    IDLE = "idle"  # no request, or it is done
    MOVE = "move"  # walking the path, or a predicted turn
    PULSE = "pulse"  # a timed turn correction (periods left in _pulse_left)
    HOLD = "hold"  # holding still until judged at rest; then finish or correct


class PathController(ABC):
    """What pure pursuit and the MPC share: the request, the believed response fed with what
    :meth:`sent` reports, and the finish of a stop or turn.

    A subclass gives :meth:`_path_command` (the twist along ``self._path`` from the pose, None:
    stop now) and :meth:`_turn_command`. A walk, turn or correction sends at most ``max_steps``
    twists. When one says stop, with a believed profile and a plan that stops at its end (or a
    turn), the controller holds still (zero twists) until it judges the robot at rest: the loop
    says it stands (``ControlInput.settled``), after a turn also with its heading steady
    (:func:`~traj_vln_mj.control.settle.heading_steady`: within a quarter of the tolerance over
    ``heading_hold_s``; at most ``heading_wait_s``). Then it corrects a robot that came to rest
    off target, at most ``max_corrections`` times and none once the body touched something
    (``ControlInput.contacts`` grew); else the request is done (None):

    - a stop farther than ``correct_beyond_m`` from the last waypoint walks a straight path from
      where the robot stands to it, backward when it is behind the robot (the heading the plan
      left it with is kept: the next capture looks where the plan looked; see :func:`flipped`);
      a correction that did not halve the miss is the last (the robot stops otherwise than
      believed: another would miss as far the other way);
    - a turn more than half the accepted max(2 deg, 5 %) off turns again, predicted like the turn
      until a correction fails to halve the error (the robot answers otherwise than believed);
      from then on each correction is a timed turn at the slowest yaw rate that turns the
      believed robot, for the periods the angle needs at the gain the last one showed
      (:func:`pulse_periods`, :func:`observed_gain`): a predicted stop cannot be right when the
      believed latency is not the robot's.
    """

    dt: float

    def __init__(self, profile: ResponseProfile | None, settings: PathSettings) -> None:
        self.profile = profile
        self.predictor = CoastPredictor(profile) if profile is not None else None
        band_w = profile.command.dead_band_yaw if profile is not None else 0.0
        #: Slowest yaw rate (rad/s) that turns the believed robot.
        self.min_wz = settings.dead_band_margin * band_w
        self._settings = settings
        self._path: np.ndarray | None = None
        self._turn: TurnRequest | None = None
        self._stop_at_end = True
        self._s = 0.0
        self._phase = _Phase.IDLE
        self._steps = 0
        self._corrections = 0
        self._contacts: int | None = None
        self._hold_since = 0.0
        self._headings: list[tuple[float, float, float, float]] = []
        self._last_error: float | None = None
        self._slow = False
        self._gain = 1.0
        self._pulse_left = 0
        self._pulse_angle = 0.0
        #: A correction walks backward to a waypoint behind the robot (its heading kept).
        self._reverse = False

    def reset(self) -> None:
        """No request; the believed robot stands."""
        self._path, self._turn, self._s, self._phase = None, None, 0.0, _Phase.IDLE
        if self.predictor is not None:
            self.predictor.reset()

    def _new_request(self) -> None:
        self._s, self._steps, self._corrections, self._contacts = 0.0, 0, 0, None
        self._last_error, self._slow, self._gain, self._pulse_left = None, False, 1.0, 0
        self._reverse = False
        self._phase = (
            _Phase.MOVE if self._path is not None or self._turn is not None else _Phase.IDLE
        )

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
        if self._phase is _Phase.IDLE:
            return None
        if self._contacts is None:
            self._contacts = state.contacts
        pose = np.asarray(state.odom_pose, dtype=np.float64)
        if self._phase is _Phase.HOLD:
            if not self._at_rest(state):
                return Twist()
            if not self._correct(state, pose):
                self._finish()
                return None
        if self._phase is _Phase.PULSE:
            if self._pulse_left > 0:
                self._pulse_left -= 1
                return Twist(0.0, 0.0, math.copysign(self.min_wz, self._pulse_angle))
            return self._hold(state)
        twist = None
        if self._steps < self._settings.max_steps:
            if self._turn is not None:
                twist = self._turn_command(pose, self._turn.target_yaw_rad)
            else:
                twist = self._path_command(pose)
        if twist is not None:
            self._steps += 1
            return twist
        if self.predictor is not None and (self._turn is not None or self._stop_at_end):
            return self._hold(state)
        self._finish()
        return None

    def _finish(self) -> None:
        """The request is done: drop it."""
        self._path, self._turn, self._phase = None, None, _Phase.IDLE

    def _hold(self, state: ControlInput) -> Twist:
        """Hold still from now until :meth:`_at_rest`."""
        self._phase, self._hold_since, self._headings = _Phase.HOLD, state.t_s, []
        return Twist()

    def _at_rest(self, state: ControlInput) -> bool:
        """Whether a hold may judge where the robot came to rest (see the class doc)."""
        if self._turn is None:
            return state.settled
        cfg = self._settings
        self._headings.append((state.t_s, 0.0, 0.0, float(state.odom_pose[2])))
        held = state.t_s - self._hold_since
        within = 0.25 * turn_tolerance(self._turn.angle_rad)
        steady = heading_steady(self._headings, within=within, hold_s=cfg.heading_hold_s)
        judged = state.settled and steady and held >= cfg.heading_hold_s - 1e-9
        return judged or held >= cfg.heading_wait_s - 1e-9

    def _correct(self, state: ControlInput, pose: np.ndarray) -> bool:
        """Start a correction of where the robot came to rest (True), or none is due."""
        touched = self._contacts is not None and state.contacts > self._contacts
        if touched or self._corrections >= self._settings.max_corrections:
            return False
        if self._turn is not None:
            err = wrap_angle(self._turn.target_yaw_rad - float(pose[2]))
            if abs(err) <= turn_tolerance(self._turn.angle_rad):
                return False
            self._correct_turn(err)
        else:
            path = self._path
            if path is None:
                return False
            miss = float(np.linalg.norm(path[-1] - pose[:2]))
            last = self._last_error
            if miss <= self._settings.correct_beyond_m or (last is not None and miss > 0.5 * last):
                return False
            self._last_error = miss
            self._path, self._s, self._phase = np.vstack([pose[:2], path[-1]]), 0.0, _Phase.MOVE
            self._reverse = float(to_base(pose, path[-1])[0]) < 0.0
        self._corrections += 1
        self._steps = 0
        return True

    def _correct_turn(self, err: float) -> None:
        """A predicted or a timed correction of the settled heading error ``err`` (rad)."""
        last = self._last_error
        if last is not None and abs(err) > 0.5 * abs(last):
            if self._slow:
                self._gain = observed_gain(self._gain, self._pulse_angle, last - err)
            self._slow = True
        self._last_error = err
        if not self._slow or self.min_wz <= 0:
            self._phase = _Phase.MOVE
            return
        n = pulse_periods(err, self.min_wz, self._gain, self.dt)
        self._pulse_left, self._pulse_angle = n, math.copysign(n * self.min_wz * self.dt, err)
        self._phase = _Phase.PULSE

    @abstractmethod
    def _path_command(self, pose: np.ndarray) -> Twist | None:
        """The twist toward the plan from odometry ``pose``; None when it is reached."""

    @abstractmethod
    def _turn_command(self, pose: np.ndarray, target_yaw: float) -> Twist | None:
        """The in-place turn toward odometry yaw ``target_yaw``; None when it is reached."""

    def _goal_base(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The last waypoint and the path's final direction in the base frame of ``pose``; None
        when it is reached: within ``reach_tolerance_m``, or past the line through it across
        the final direction (a unicycle passing beside it would otherwise circle back to it; a
        robot that came to rest farther than ``correct_beyond_m`` walks back, see the class
        doc)."""
        path = self._path
        if path is None:
            return None
        goal_base = to_base(pose, path[-1])
        c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
        d = final_direction(path)
        along = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        reached = float(np.linalg.norm(goal_base)) <= self._settings.reach_tolerance_m
        if reached or float(goal_base @ along) <= 0.0:
            return None
        return goal_base, along

    def _stop_in_time(self, twist: Twist, goal_base: np.ndarray, along: np.ndarray) -> Twist | None:
        """With a believed profile: ``twist`` lowered (or None) so the predicted rest ends on the
        line through the last waypoint across the final direction ``along`` (base frame now)."""
        predictor = self.predictor
        if predictor is None or (twist.vx == 0 and twist.vy == 0) or not self._stop_at_end:
            return twist
        remaining = float(goal_base @ along)

        def rest(t: Twist | None) -> float:
            return float(predictor.rest_after(t, self.dt)[:2] @ along)

        return scale_to_rest(
            twist,
            rest,
            remaining,
            lambda t, k: Twist(t.vx * k, t.vy * k, t.wz),
            stop_margin=0.01,
        )

    def _arrival_pose(self, pose: np.ndarray) -> np.ndarray:
        """Where the believed robot will be when a command sent now takes effect: ``pose``
        moved by what the commands in flight do over the believed latency (``pose`` without a
        profile)."""
        predictor = self.predictor
        if predictor is None or predictor.profile.command.latency_s <= 0:
            return pose
        rows = predictor.model.clone().advance(predictor.profile.command.latency_s)
        moved = integrate_pose2d(np.zeros(3), rows)
        c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
        return np.array(
            [
                pose[0] + c * moved[0] - s * moved[1],
                pose[1] + s * moved[0] + c * moved[1],
                pose[2] + moved[2],
            ]
        )


__all__ = [
    "PathController",
    "PathSettings",
    "final_direction",
    "flipped",
    "nearest_arc_length",
    "observed_gain",
    "point_at",
    "polyline_lengths",
    "pulse_periods",
    "scale_to_rest",
    "to_base",
    "turn_in_time",
]
