"""The shipped controller: the waypoint follower with stop-in-time and turn corrections.

:class:`FollowerController` implements the :class:`~traj_vln_mj.control.controller.Controller`
protocol around :class:`~traj_vln_mj.control.follower.WaypointFollower` and, when a believed
response profile is given (not on the kinematic plant, which has neither latency nor coast), a
:class:`~traj_vln_mj.control.coast.CoastPredictor` fed with every command the loop sends:

- a :class:`~traj_vln_mj.control.controller.Plan` (``stop_at_end``): follow the odometry-frame
  waypoints nearest first; on the last one, send only what still lets the robot come to rest
  before it (a slower twist, found by bisection, or none); then it holds still (zero twists)
  until the loop says the robot stands (``ControlInput.settled``), and a robot farther than
  ``reach_tolerance`` from the last waypoint walks to it again, at most ``max_corrections``
  times. Without ``stop_at_end`` (async planning) the plan is followed plainly: a newer plan
  replaces it. Without a believed profile the request ends when the follower stops.
- a :class:`~traj_vln_mj.control.controller.TurnRequest`: turn in place, stopping in time for the
  predicted coast; then hold still until the robot stands (``ControlInput.settled``), meanwhile
  a robot more than half the accepted max(2 deg, 5 %) off once the believed response is at rest
  turns again (predicted like the turn, or slowly just above the believed dead band on odometry
  once a predicted correction fell short), at most ``max_corrections`` times, none once the
  body touched something (``ControlInput.contacts`` grew); with no correction left the request
  ends at once (the next capture's settle waits on).

Frames and units as in the protocol: odometry poses (x, y, yaw) m / rad, twists in the base
frame now (m/s, rad/s).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numpy as np

from traj_vln_mj.control.coast import CoastPredictor
from traj_vln_mj.control.controller import ControlInput, Plan, TurnRequest
from traj_vln_mj.control.follower import FollowerConfig, Twist, WaypointFollower, turn_twist
from traj_vln_mj.control.response import ResponseProfile
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle


class _Phase(Enum):
    IDLE = "idle"  # no request, or the request is done
    FOLLOW = "follow"  # following the plan's waypoints
    CHECK = "check"  # a stop was sent: once settled, correct or finish
    TURN = "turn"  # turning toward the target yaw (predicted)
    HOLD = "hold"  # after a turn: correct once the believed response rests off target
    CORRECT = "correct"  # a slow turn on odometry (a predicted correction fell short)


def turn_tolerance(angle_rad: float) -> float:
    """How far off a settled turn by ``angle_rad`` may end before it is corrected (rad): half the
    accepted max(2 deg, 5 %)."""
    return 0.5 * max(math.radians(2.0), 0.05 * abs(angle_rad))


def scaled_twist(
    twist: Twist,
    rest: Callable[[float], float],
    goal: float,
    make: Callable[[Twist, float], Twist],
) -> Twist:
    """``make(twist, k)`` for the factor ``k`` in [0, 1] whose predicted rest ``rest(k)`` is
    ``goal`` (six bisection steps, the lower bound kept)."""
    lo, hi = 0.0, 1.0
    for _ in range(6):
        mid = 0.5 * (lo + hi)
        if rest(mid) > goal:
            hi = mid
        else:
            lo = mid
    return make(twist, lo)


class FollowerController:
    """The shipped follower behind the Controller protocol (see the module doc)."""

    @dataclass(frozen=True, kw_only=True)
    class Config(FollowerConfig):
        """The follower's limits and gains (:class:`FollowerConfig`) and the controller's own:
        ``max_corrections`` of a stop or turn that settles off target, ``coast_prediction``
        (stop in time for the believed latency and coast; off: stop when there), ``max_steps``
        control periods at most per follow, turn or correction."""

        max_corrections: int = 20
        coast_prediction: bool = True
        max_steps: int = 200

        def __post_init__(self) -> None:
            super().__post_init__()
            for name in ("max_corrections", "max_steps"):
                if getattr(self, name) < 0:
                    raise ConfigError(f"follower {name} must be >= 0, got {getattr(self, name)}")

    def __init__(self, config: Config | None = None, *, profile: ResponseProfile | None = None):
        self.config = config or FollowerController.Config()
        self.dt = self.config.dt
        self.follower = WaypointFollower(self.config)
        use = profile is not None and self.config.coast_prediction
        self.predictor = CoastPredictor(profile) if use and profile is not None else None
        self._phase = _Phase.IDLE
        self._targets = np.zeros((0, 2))
        self._stop_at_end = True
        self._steps = 0
        self._attempt = 0
        self._target_yaw = 0.0
        self._tolerance = 0.0
        self._corrections = 0
        self._limit = 0
        self._last_error: float | None = None
        self._contacts: int | None = None

    # -- the protocol -----------------------------------------------------------------------------

    def reset(self) -> None:
        """No request; the believed response stands."""
        if self.predictor is not None:
            self.predictor.reset()
        self.follower.set_waypoints(np.zeros((0, 2)))
        self._phase = _Phase.IDLE

    def set_plan(self, plan: Plan) -> None:
        """Follow ``plan.odom_waypoints`` (an empty plan: stand, the current request dropped)."""
        self._targets = np.asarray(plan.odom_waypoints, dtype=np.float64).reshape(-1, 2)
        self.follower.set_waypoints(self._targets)
        self._stop_at_end = plan.stop_at_end
        self._steps = 0
        self._attempt = 0
        self._phase = _Phase.FOLLOW if len(self._targets) else _Phase.IDLE

    def request_turn(self, turn: TurnRequest) -> None:
        """Turn to the odometry yaw ``turn.target_yaw_rad``; the current plan is dropped."""
        self.follower.set_waypoints(np.zeros((0, 2)))
        self._target_yaw = turn.target_yaw_rad
        self._tolerance = turn_tolerance(turn.angle_rad)
        self._steps = 0
        self._corrections = 0
        self._limit = self.config.max_corrections
        self._last_error = None
        self._contacts = None
        self._phase = _Phase.TURN

    def step(self, state: ControlInput) -> Twist | None:
        """The twist for this period (zero: hold still), or None once the request is done."""
        while True:
            phase = self._phase
            twist = self._STEPS[phase](self, state)
            if twist is not None or self._phase is phase:
                return twist

    def sent(self, twist: Twist | None, dt: float) -> None:
        """Keep the believed response in step with what went out."""
        if self.predictor is None:
            return
        if twist is None:
            self.predictor.waited(dt)
        else:
            self.predictor.sent(twist, dt)

    # -- plans ------------------------------------------------------------------------------------

    def _follow(self, state: ControlInput) -> Twist | None:
        if self._stop_at_end and self._steps >= self.config.max_steps:
            self._phase = _Phase.CHECK
            return None
        odometry = state.odom_pose
        twist = self.follower.step(odometry)
        if twist is not None and self._on_last_waypoint():
            twist = self._stop_in_time(twist, odometry, self._targets[-1])
        if twist is None:
            self._phase = _Phase.CHECK if self._stop_at_end else _Phase.IDLE
            return None
        self._steps += 1
        return twist

    def _check(self, state: ControlInput) -> Twist | None:
        """Hold still until settled; then walk to the last waypoint again when off it, or
        finish."""
        if self.predictor is None:
            self._phase = _Phase.IDLE
            return None
        if not state.settled:
            return Twist()
        self._attempt += 1
        goal = self._targets[-1]
        off = float(np.linalg.norm(goal - np.asarray(state.odom_pose)[:2]))
        if self._attempt > self.config.max_corrections or off <= self.config.reach_tolerance:
            self._phase = _Phase.IDLE
            return None
        self.follower.set_waypoints(self._targets[-1:])
        self._steps = 0
        self._phase = _Phase.FOLLOW
        return None

    def _on_last_waypoint(self) -> bool:
        f = self.follower
        return (
            self._stop_at_end and self.predictor is not None and f.reached == len(f.waypoints) - 1
        )

    def _stop_in_time(
        self, twist: Twist, odometry: np.ndarray, goal_xy: np.ndarray
    ) -> Twist | None:
        """``twist`` when the robot, sending it once more, still comes to rest before the goal;
        a slower one that rests on it; None (stop now) when resting now already reaches it.
        Along-track distances in the base frame now."""
        predictor = self.predictor
        assert predictor is not None  # internal: only called with a predictor
        x, y, yaw = (float(v) for v in odometry)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = float(goal_xy[0]) - x, float(goal_xy[1]) - y
        fx, fy = c * dx + s * dy, -s * dx + c * dy
        dist = math.hypot(fx, fy)
        if dist < 1e-6:
            return None
        u = np.array([fx, fy]) / dist
        dt = self.dt

        def rest(scale: float) -> float:
            t = Twist(twist.vx * scale, twist.vy * scale, twist.wz) if scale > 0 else None
            return float(predictor.rest_after(t, dt)[:2] @ u)

        if rest(1.0) <= dist:
            return twist
        if rest(0.0) >= dist - 0.01:
            return None
        return scaled_twist(twist, rest, dist, lambda t, k: Twist(t.vx * k, t.vy * k, t.wz))

    # -- turns ------------------------------------------------------------------------------------

    def _turn(self, state: ControlInput) -> Twist | None:
        """Toward the target yaw, stopping in time for the predicted coast."""
        cfg = self.config
        if self._steps >= cfg.max_steps:
            self._phase = _Phase.HOLD
            return None
        yaw = float(state.odom_pose[2])
        target = self._target_yaw
        twist = turn_twist(yaw, target, cfg)
        if twist is not None and self.predictor is not None:
            twist = self._turn_in_time(twist, wrap_angle(target - yaw))
        if twist is None:
            self._phase = _Phase.HOLD
            return None
        self._steps += 1
        return twist

    def _turn_in_time(self, twist: Twist, err: float) -> Twist | None:
        """``twist``, a slower one, or None so the predicted rest lands on ``err`` (rad)."""
        predictor = self.predictor
        assert predictor is not None  # internal: only called with a predictor
        cfg = self.config
        sign = 1.0 if err >= 0 else -1.0

        def rest(scale: float) -> float:
            t = Twist(0.0, 0.0, twist.wz * scale) if scale > 0 else None
            return sign * float(predictor.rest_after(t, cfg.dt)[2])

        if rest(1.0) <= abs(err):
            return twist
        if rest(0.0) >= abs(err) - 0.2 * cfg.turn_tolerance:
            return None
        return scaled_twist(twist, rest, abs(err), lambda t, k: Twist(0.0, 0.0, t.wz * k))

    def _hold(self, state: ControlInput) -> Twist | None:
        """While the loop waits until settled: once the believed response rests more than the
        tolerance off the target, turn again (predicted, or slowly once one fell short)."""
        predictor = self.predictor
        if predictor is None:
            return self._finish(state)
        if self._contacts is None:
            self._contacts = state.contacts
        if state.contacts > self._contacts:
            self._limit = self._corrections  # the body touches something: stop turning
        err = wrap_angle(self._target_yaw - float(state.odom_pose[2]))
        tol = self._tolerance
        at_rest = abs(float(predictor.rest_after(None, self.dt)[2])) < 0.1 * tol
        if not (at_rest and abs(err) > tol):
            return self._finish(state)
        if self._corrections >= self._limit:
            self._phase = _Phase.IDLE  # no correction left: done now
            return None
        self._corrections += 1
        last = self._last_error
        self._steps = 0
        if last is not None and err * last > 0 and abs(err) > 0.5 * abs(last):
            self._phase = _Phase.CORRECT
        else:
            self._last_error = err
            self._phase = _Phase.TURN
        return None

    def _correct(self, state: ControlInput) -> Twist | None:
        """Turn slowly (just above the believed dead band) toward the target on odometry until
        within a third of the tolerance."""
        cfg = self.config
        predictor = self.predictor
        err = wrap_angle(self._target_yaw - float(state.odom_pose[2]))
        if predictor is None or self._steps >= cfg.max_steps or abs(err) <= self._tolerance / 3:
            self._phase = _Phase.HOLD
            return None
        slow = 1.3 * predictor.profile.command.dead_band_yaw
        wz = math.copysign(min(cfg.max_wz, max(slow, cfg.heading_gain * abs(err))), err)
        self._steps += 1
        return Twist(0.0, 0.0, wz)

    def _finish(self, state: ControlInput) -> Twist | None:
        """Hold still until the robot stands; then the request is done."""
        if not state.settled:
            return Twist()
        self._phase = _Phase.IDLE
        return None

    def _idle(self, state: ControlInput) -> Twist | None:
        return None

    _STEPS: dict[_Phase, Callable[[FollowerController, ControlInput], Twist | None]] = {
        _Phase.IDLE: _idle,
        _Phase.FOLLOW: _follow,
        _Phase.CHECK: _check,
        _Phase.TURN: _turn,
        _Phase.HOLD: _hold,
        _Phase.CORRECT: _correct,
    }
