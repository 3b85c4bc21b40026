"""FollowerController behind the Controller protocol, in a closed loop with a small harness (no
episode loop): a plant that realises the BELIEVED response profile exactly (so predictions come
true), a settle verdict from the loop's SettleRule. A 0.6 m stop and a 15 degree turn end on
target; the controller holds still (zero twists) until told the robot stands; make_controller
builds the follower with a profile except on the kinematic plant and refuses unknown names."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.control.controller import ControlInput, Controller, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.follower_controller import FollowerController
from traj_vln_mj.control.registry import ControllerSpec, make_controller
from traj_vln_mj.control.response import ResponseModel, integrate_pose2d, load_response_profile
from traj_vln_mj.control.settle import SettleRule
from traj_vln_mj.errors import UnknownNameError


class _Harness:
    """Runs one request: step, send, advance the believed response, settle verdict."""

    def __init__(self, controller: FollowerController, profile=None) -> None:
        self.c = controller
        self.model = ResponseModel(profile) if profile is not None else None
        self.duration = profile.command.command_duration_s if profile is not None else 0.0
        self.pose = np.zeros(3)
        self.t = 0.0
        self.rows = [(0.0, 0.0, 0.0, 0.0)]
        self.sent: list[Twist] = []
        self.rule = SettleRule()

    def run(self, max_periods: int = 2000) -> None:
        waited = 0.0
        for _ in range(max_periods):
            settled = self.rule.settled(self.rows[-200:]) or waited >= self.rule.max_wait_s
            twist = self.c.step(ControlInput(self.t, self.pose.copy(), None, settled))
            if twist is None:
                return
            self.sent.append(twist)
            self._advance(twist)
            waited = waited + self.c.dt if twist == Twist() else 0.0
        raise AssertionError("the request never finished")

    def _advance(self, twist: Twist) -> None:
        dt = self.c.dt
        if self.model is None:  # kinematic: the command is the motion
            rows = np.array([[dt, twist.vx, twist.vy, twist.wz]])
        else:
            self.model.command(twist, self.duration)
            rows = self.model.advance(dt)
        self.c.sent(twist, dt)
        self.pose = integrate_pose2d(self.pose, rows)
        self.t += dt
        self.rows.append((self.t, *self.pose))


def _plan(x: float) -> Plan:
    pts = np.array([[x, 0.0]])
    return Plan(odom_waypoints=pts, base_waypoints=pts, capture_odom_pose=np.zeros(3))


def test_the_follower_is_a_controller():
    assert isinstance(FollowerController(), Controller)


def test_kinematic_stop_ends_within_reach_tolerance():
    c = FollowerController()
    h = _Harness(c)
    c.set_plan(_plan(0.6))
    h.run()
    assert abs(h.pose[0] - 0.6) <= c.config.reach_tolerance and abs(h.pose[1]) < 1e-9
    assert all(t.vx >= c.config.min_speed - 1e-9 for t in h.sent)  # never inside the dead band


def test_a_turn_holds_still_until_settled_then_finishes():
    c = FollowerController()
    h = _Harness(c)
    c.request_turn(TurnRequest(angle_rad=math.radians(15.0), from_yaw_rad=0.0))
    h.run()
    assert abs(h.pose[2] - math.radians(15.0)) <= c.config.turn_tolerance + 1e-9
    moving = [t for t in h.sent if t != Twist()]
    assert moving and h.sent[len(moving) :] == [Twist()] * (len(h.sent) - len(moving))
    assert len(h.sent) > len(moving)  # it waited for the settle verdict
    assert c.step(ControlInput(h.t, h.pose, None, True)) is None  # done stays done


def test_with_the_believed_profile_stop_and_turn_land_on_target():
    profile = load_response_profile()
    c = FollowerController(profile=profile)
    h = _Harness(c, profile)
    c.set_plan(_plan(0.6))
    h.run()
    assert abs(h.pose[0] - 0.6) <= c.config.reach_tolerance
    c.request_turn(TurnRequest(angle_rad=math.radians(15.0), from_yaw_rad=float(h.pose[2])))
    start = float(h.pose[2])
    h.run()
    # the turn's own acceptance: within half of max(2 deg, 5 %) once settled
    assert abs(math.degrees(h.pose[2] - start) - 15.0) <= 1.0


def test_without_coast_prediction_the_profile_is_ignored():
    c = FollowerController(FollowerController.Config(coast_prediction=False), profile=None)
    assert c.predictor is None
    c = FollowerController(
        FollowerController.Config(coast_prediction=False), profile=load_response_profile()
    )
    assert c.predictor is None


def test_make_controller_builds_the_follower_and_refuses_unknown_names():
    assert make_controller(ControllerSpec(), kinematic=True).predictor is None
    assert make_controller(ControllerSpec(), kinematic=False).predictor is not None
    with pytest.raises(UnknownNameError, match="follower"):
        make_controller(ControllerSpec(name="nope"), kinematic=False)
