"""The stall detector (pure): commanded motion above the dead band with odometry moving less than
0.03 m and 2 deg over 1.0 s, counted after the latency and the start hold; and Plant.stop() on
the simulated plants (zero twist at once, no lapse)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.stall import MAX_STALLS, StallConfig, StallDetector

CFG = StallConfig()  # latency 0.15 + start hold 0.35 = 0.5 s grace, 1.0 s window


def _feed(detector, twist, poses, dt=0.1):
    """Observe ``poses`` (one per period); the times (s) at which a stall was reported."""
    return [round(i * dt, 6) for i, p in enumerate(poses) if detector.observe(i * dt, twist, p)]


def test_a_commanded_robot_that_does_not_move_stalls_after_grace_and_window():
    d = StallDetector(CFG)
    stuck = [np.array([1.0, 2.0, 0.3])] * 40
    # first moving command at 0 s; counted from 0.5 s; a full window at 1.5 s; the next one
    # starts at 1.6 s (the window restarts after a stall): 1.6 + 0.5 + 1.0
    assert _feed(d, Twist(0.4, 0.0, 0.0), stuck) == [1.5, 3.1]
    assert d.stalls == 2 and not d.exhausted
    assert _feed(StallDetector(CFG), Twist(0.0, 0.0, 0.3), stuck[:16]) == [1.5]  # a turn too


def test_motion_above_the_thresholds_or_a_command_in_the_dead_band_is_no_stall():
    walking = [np.array([0.029 * i, 0.0, 0.0]) for i in range(40)]  # 0.29 m/s
    assert _feed(StallDetector(CFG), Twist(0.4, 0.0, 0.0), walking) == []
    creeping = [np.array([0.0025 * i, 0.0, 0.0]) for i in range(40)]  # 0.025 m per second
    assert _feed(StallDetector(CFG), Twist(0.4, 0.0, 0.0), creeping) != []
    turning = [np.array([0.0, 0.0, math.radians(0.25) * i]) for i in range(40)]  # 2.5 deg/s
    assert _feed(StallDetector(CFG), Twist(0.0, 0.0, 0.5), turning) == []
    still = [np.zeros(3)] * 40
    assert _feed(StallDetector(CFG), Twist(0.1, 0.05, 0.1), still) == []  # in the dead band


def test_a_robot_swaying_in_place_stalls_on_its_net_motion():
    """A legged body pushing against an obstacle sways 0.06 m sideways and 5 deg (a 1 s period)
    but gets nowhere: its net motion over the window is under the thresholds, so it stalls; the
    same sway while walking 0.29 m/s is no stall."""
    sway = [
        np.array(
            [0.0, 0.06 * math.sin(math.pi * i / 5), math.radians(5) * math.sin(math.pi * i / 5)]
        )
        for i in range(40)
    ]
    assert _feed(StallDetector(CFG), Twist(0.4, 0.0, 0.0), sway) == [1.5, 3.1]
    walking = [p + np.array([0.029 * i, 0.0, 0.0]) for i, p in enumerate(sway)]
    assert _feed(StallDetector(CFG), Twist(0.4, 0.0, 0.0), walking) == []


def test_a_pause_in_the_command_restarts_the_grace_and_three_stalls_exhaust():
    d = StallDetector(CFG)
    still = np.zeros(3)
    for i in range(14):
        assert not d.observe(0.1 * i, Twist(0.4), still)
    assert not d.observe(1.4, Twist(), still)  # a stop: the window starts again
    assert not d.observe(1.5, Twist(0.4), still)
    t = 1.5
    while d.stalls < MAX_STALLS:
        t += 0.1
        d.observe(t, Twist(0.4), still)
        assert t < 10
    assert d.exhausted


def test_the_stall_thresholds_come_from_the_believed_profile():
    from traj_vln_mj.control.response import load_response_profile

    profile = load_response_profile()
    cfg = StallConfig.from_profile(profile)
    assert cfg.grace_s == pytest.approx(profile.command.latency_s + profile.command.start_hold_s)
    assert (cfg.window_s, cfg.min_distance_m) == (1.0, 0.03)
    assert cfg.min_turn_rad == pytest.approx(math.radians(2.0))


def test_stop_on_the_response_plant_drops_the_command_at_once():
    from traj_vln_mj.control.response import ResponseModel

    model = ResponseModel()
    model.command(Twist(0.4, 0.0, 0.0), 10.0)
    model.advance(2.0)
    assert model.velocity[0] > 0.3
    model.stop()
    assert model.target(model.time + 1.0) == (0.0, 0.0, 0.0)  # nothing in force, no lapse
