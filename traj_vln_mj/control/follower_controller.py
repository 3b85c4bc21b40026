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
  predicted coast; then hold still until the robot stands (``ControlInput.settled``) with its
  heading steady (:func:`~traj_vln_mj.control.settle.heading_steady`: within a quarter of the
  correction threshold over ``heading_hold_s``; a G1's pelvis settles back over its feet for
  seconds after a turn), at most ``heading_wait_s``; a settled yaw more than
  ``turn_accept_share`` (0.6) of the accepted max(2 deg, 5 %) off turns again, at most
  ``max_corrections`` times, and holds again (inside that band the turn is done: chasing the
  last degree costs a hold of 2-3 s a try and exposes the turn to more odometry drift than it
  removes). A correction is predicted like the turn, aimed ``err / gain`` past the heading now:
  the standing G1 keeps only a share of each move once it settles back (about 0.7 on the
  physics plant), so the gain is the settled change per aimed change the last predicted
  correction showed (:func:`observed_gain`); a turn's first correction uses the gain the first
  corrections of this controller's earlier turns showed (averaged, within [0.5, 1]; reset with
  :meth:`FollowerController.reset`). Corrections stay predicted until one fails to halve the
  error (the robot answers otherwise than believed) or the body touched something
  (``ControlInput.contacts`` grew); from then on they are slow timed turns (just above the
  believed dead band, for the periods the angle needs at the gain last observed: a turn
  stopped on odometry would end before the feet step, the pelvis twisting over them and
  settling back). A touch while turning slowly in place is no collision course (an arm
  brushing furniture): the corrections go on; a slow correction that touched and did not
  bring the settled yaw at least 10 % nearer the target counts as a stall, and
  ``max_touch_stalls`` stalls end the corrections (the body is held).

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
from traj_vln_mj.control.settle import heading_steady
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle


class _Phase(Enum):
    IDLE = "idle"  # no request, or the request is done
    FOLLOW = "follow"  # following the plan's waypoints
    CHECK = "check"  # a stop was sent: once settled, correct or finish
    TURN = "turn"  # turning toward the target yaw (predicted)
    HOLD = "hold"  # after a turn: settle, then correct when the settled yaw is off target
    CORRECT = "correct"  # a slow timed turn (a predicted correction fell short, or a touch)


def turn_accepted(angle_rad: float) -> float:
    """How far off a settled turn by ``angle_rad`` is accepted (rad): max(2 deg, 5 %)."""
    return max(math.radians(2.0), 0.05 * abs(angle_rad))


def turn_tolerance(angle_rad: float) -> float:
    """Half the accepted error of a settled turn by ``angle_rad`` (rad): the path controllers
    correct beyond it (the follower beyond ``Config.turn_accept_share`` of the accepted)."""
    return 0.5 * turn_accepted(angle_rad)


def observed_gain(gain: float, commanded: float, change: float) -> float:
    """The next correction's gain after one that aimed ``commanded`` (rad, signed) and moved
    the settled heading by ``change``: their ratio, within [0.5, 2] times ``gain`` and
    [0.3, 1.5] (the standing G1 settles back over its feet by a share of each move)."""
    ratio = change / commanded if abs(commanded) > 1e-12 else gain
    return float(min(1.5, min(2.0 * gain, max(0.3, 0.5 * gain, ratio))))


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
        control periods at most per follow, turn or correction; a turn is judged once its
        heading stayed steady for ``heading_hold_s`` seconds, waiting at most
        ``heading_wait_s`` seconds; ``max_touch_stalls`` slow corrections that touched
        something and got nowhere end a turn's corrections; a settled turn is corrected when more
        than ``turn_accept_share`` of the accepted max(2 deg, 5 %) off."""

        max_corrections: int = 20
        coast_prediction: bool = True
        max_steps: int = 200
        heading_hold_s: float = 0.5
        heading_wait_s: float = 4.0
        max_touch_stalls: int = 3
        turn_accept_share: float = 0.6

        def __post_init__(self) -> None:
            super().__post_init__()
            if not 0.0 < self.turn_accept_share <= 1.0:
                raise ConfigError(
                    f"follower turn_accept_share must be in (0, 1], got {self.turn_accept_share}"
                )
            for name in ("max_corrections", "max_steps", "heading_hold_s", "heading_wait_s"):
                if getattr(self, name) < 0:
                    raise ConfigError(f"follower {name} must be >= 0, got {getattr(self, name)}")
            if self.max_touch_stalls < 1:
                raise ConfigError(
                    f"follower max_touch_stalls must be >= 1, got {self.max_touch_stalls}"
                )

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
        self._aim_yaw = 0.0
        self._tolerance = 0.0
        self._corrections = 0
        self._last_error: float | None = None
        self._contacts: int | None = None
        self._hold_since: float | None = None
        self._headings: list[tuple[float, float, float, float]] = []
        self._slow = False
        self._touched = False
        self._touch_stalls = 0
        self._gain = 1.0
        self._turn_gain = 1.0
        self._first_gain = 1.0
        self._correct_left = 0
        self._correct_wz = 0.0
        self._correct_contacts = 0

    # -- the protocol -----------------------------------------------------------------------------

    def reset(self) -> None:
        """No request; the believed response stands."""
        if self.predictor is not None:
            self.predictor.reset()
        self._first_gain = 1.0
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
        self._target_yaw = self._aim_yaw = turn.target_yaw_rad
        self._tolerance = self.config.turn_accept_share * turn_accepted(turn.angle_rad)
        self._steps = 0
        self._corrections = 0
        self._last_error = None
        self._contacts = None
        self._hold_since = None
        self._headings = []
        self._slow = self._touched = False
        self._touch_stalls = 0
        self._gain = 1.0
        self._turn_gain = self._first_gain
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
        if self.predictor is not None:
            self.predictor.observe(twist, dt)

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
        target = self._aim_yaw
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
        """Hold still until settled with a steady heading (at most ``heading_wait_s``); then
        finish, or correct a settled yaw more than the tolerance off the target."""
        if self.predictor is None:
            return self._finish(state)
        if self._contacts is None:
            self._contacts = state.contacts  # touches from here on make corrections slow
        cfg = self.config
        if self._hold_since is None:
            self._hold_since = state.t_s
            self._headings = []
        self._headings.append((state.t_s, 0.0, 0.0, float(state.odom_pose[2])))
        held = state.t_s - self._hold_since
        steady = heading_steady(
            self._headings, within=0.25 * self._tolerance, hold_s=cfg.heading_hold_s
        )
        judged = state.settled and steady and held >= cfg.heading_hold_s - 1e-9
        if not judged and held < cfg.heading_wait_s - 1e-9:
            return Twist()
        self._hold_since = None
        err = wrap_angle(self._target_yaw - float(state.odom_pose[2]))
        if self._touched and abs(err) > 0.9 * abs(self._last_error or 0.0):
            self._touch_stalls += 1  # a slow correction touched and got nowhere
        self._touched = False
        stalled = self._touch_stalls >= cfg.max_touch_stalls
        done = stalled or self._corrections >= cfg.max_corrections
        if abs(err) <= self._tolerance or done:
            self._phase = _Phase.IDLE
            return None
        self._start_correction(err, state.contacts)
        return None

    def _start_correction(self, err: float, contacts: int) -> None:
        """Correct the settled error ``err`` (rad): predicted, aimed ``err / gain`` past the
        heading now at the gain the last predicted correction showed, or slowly (see the module
        doc)."""
        last = self._last_error
        if last is not None and not self._slow:  # the last predicted correction moved it
            self._turn_gain = observed_gain(self._turn_gain, last / self._turn_gain, last - err)
            if self._corrections == 1:  # a turn's first correction: a large move, a steady gain
                self._first_gain = min(1.0, max(0.5, 0.5 * (self._first_gain + self._turn_gain)))
        if last is not None and abs(err) > 0.5 * abs(last):
            if self._slow:  # the last slow turn did too little (or too much): rescale the next
                self._gain = observed_gain(self._gain, last / self._gain, last - err)
            self._slow = True
        self._slow = self._slow or (self._contacts is not None and contacts > self._contacts)
        self._corrections += 1
        self._last_error = err
        self._steps = 0
        if not self._slow:
            self._aim_yaw = wrap_angle(self._target_yaw - err + err / self._turn_gain)
            self._phase = _Phase.TURN
            return
        predictor = self.predictor
        assert predictor is not None  # internal: only called with a predictor
        cfg = self.config
        rate = min(cfg.max_wz, 1.3 * predictor.profile.command.dead_band_yaw)
        angle = err / self._gain
        self._correct_left = max(1, round(abs(angle) / (rate * cfg.dt)))
        self._correct_wz = math.copysign(rate, angle)
        self._correct_contacts = contacts
        self._phase = _Phase.CORRECT

    def _correct(self, state: ControlInput) -> Twist | None:
        """A slow timed turn: the periods :meth:`_start_correction` set, then hold again
        (noting whether it touched something: a stall when it also got nowhere)."""
        if self._correct_left <= 0 or self._steps >= self.config.max_steps:
            self._touched = state.contacts > self._correct_contacts
            self._phase = _Phase.HOLD
            return None
        self._correct_left -= 1
        self._steps += 1
        return Twist(0.0, 0.0, self._correct_wz)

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
