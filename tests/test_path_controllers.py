"""The path controllers' (pure pursuit, MPC) finish of a walk or turn when the robot does not
answer as believed, and the pieces it is made of (no episode: a closed loop on the response
plant of ``tests/controller_harness.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.controller_harness import drive, make_plant, odometry, straight_plan
from traj_vln_mj.control.controller import ControlInput, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.path_controller import (
    final_direction,
    flipped,
    observed_gain,
    pulse_periods,
)
from traj_vln_mj.control.profile_ranges import with_values
from traj_vln_mj.control.pure_pursuit import (
    DeadBandModulator,
    PurePursuitConfig,
    PurePursuitController,
)
from traj_vln_mj.control.response import FreeFloorBase, load_response_profile

PROFILE = load_response_profile()
#: The robot acts 0.5 s late with no start hold; the controllers believe 0.15 s and 0.35 s.
SPLIT = with_values(PROFILE, {"command.latency_s": 0.5, "command.start_hold_s": 0.0})


def _controllers() -> list:
    mpc = pytest.importorskip("traj_vln_mj.control.mpc")  # needs the mpc extra (CasADi)
    return [PurePursuitController, mpc.MpcController]


def test_dead_band_modulator_realises_slow_yaw_rates_on_average() -> None:
    """0.07 rad/s asked with a 0.2 rad/s level: only 0.07 (which the believed robot ignores) or
    0.2 go out; the periods at 0.2 realise 0.07 on average over 10 s within one period's worth,
    the residual stays within half a period's angle; rates at or above the level pass
    unchanged."""
    mod = DeadBandModulator(0.2)
    sent = [mod(0.07, 0.1) for _ in range(100)]
    assert set(sent) == {0.07, 0.2}
    realised = [w if w >= 0.2 else 0.0 for w in sent]
    assert np.mean(realised) == pytest.approx(0.07, abs=0.2 / 100)
    assert abs(mod.residual) <= 0.5 * 0.2 * 0.1 + 1e-12
    assert mod(-0.35, 0.1) == -0.35 and mod.residual == 0.0
    assert DeadBandModulator(0.0)(0.01, 0.1) == 0.01


def test_pulse_periods_and_observed_gain() -> None:
    """A timed turn of 0.1 rad at 0.2 rad/s and gain 0.5 takes 10 periods of 0.1 s; the next
    gain is what the last turn showed, within [0.5, 2] x the last and [0.3, 1.5]."""
    assert pulse_periods(0.1, 0.2, 0.5, 0.1) == 10
    assert pulse_periods(-0.001, 0.2, 1.0, 0.1) == 1
    assert observed_gain(1.0, 0.2, 0.16) == pytest.approx(0.8)
    assert observed_gain(1.0, -0.2, -0.3) == pytest.approx(1.5)
    assert observed_gain(1.0, 0.2, 0.0) == pytest.approx(0.5)  # swallowed: the next doubles
    assert observed_gain(0.4, 0.2, 0.0) == pytest.approx(0.3)


def test_final_direction_and_flipped_pose() -> None:
    """The last non-degenerate segment's direction; a flipped pose faces the other way."""
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_allclose(final_direction(path), [0.0, 1.0])
    np.testing.assert_allclose(flipped(np.array([1.0, 2.0, 0.5])), [1.0, 2.0, 0.5 - math.pi])


def test_walk_ends_past_the_goal_line() -> None:
    """A robot beside the last waypoint, past the line through it across the path, is done
    (None without a profile) instead of circling back; one before the line walks on."""
    controller = PurePursuitController()
    controller.set_plan(straight_plan(1.0))
    past = ControlInput(0.0, np.array([1.01, 0.08, 0.0]), None)
    before = ControlInput(0.0, np.array([0.90, 0.08, 0.0]), None)
    twist = controller.step(before)
    assert twist is not None and twist.vx > 0
    assert controller.step(past) is None


def test_max_steps_ends_a_walk() -> None:
    """A walk sends at most ``max_steps`` twists (without a profile it is then done)."""
    controller = PurePursuitController(PurePursuitConfig(max_steps=5))
    run = drive(controller, FreeFloorBase(), straight_plan(3.0))
    assert sum(1 for t in run.twists if t != Twist()) == 5


@pytest.mark.parametrize("cls", _controllers(), ids=["pure-pursuit", "mpc"])
@pytest.mark.parametrize("degrees", [30.0, -60.0, 15.0])
def test_turn_settles_within_tolerance_when_the_latency_is_not_the_believed(
    cls: type, degrees: float
) -> None:
    """The robot acts 0.5 s late (believed: 0.15 s plus a 0.35 s start hold): the predicted
    turn overshoots, and the timed corrections bring the settled heading within the accepted
    max(2 deg, 5 %) (the fault suite's ``latency-split``; predicted corrections alone stayed
    about 3 deg off)."""
    plant = make_plant(SPLIT)
    plant.reset(np.zeros(3))
    drive(cls(profile=PROFILE), plant, TurnRequest(angle_rad=math.radians(degrees), from_yaw_rad=0))
    for _ in range(30):  # let it settle fully before judging
        plant.apply(Twist(), 0.1)
    assert abs(math.degrees(odometry(plant)[2]) - degrees) < max(2.0, 0.05 * abs(degrees))


@pytest.mark.parametrize("cls", _controllers(), ids=["pure-pursuit", "mpc"])
def test_stop_beyond_the_waypoint_walks_back_keeping_the_heading(cls: type) -> None:
    """The robot acts 0.7 s late and comes to rest more than ``correct_beyond_m`` (0.10 m)
    past the last waypoint: it walks back backward (its heading kept within 10 deg), and that
    correction, missing as far the other way (the same late stop), is the last: the final miss
    is no larger than the overshoot."""
    late = with_values(PROFILE, {"command.latency_s": 0.7, "command.start_hold_s": 0.0})
    plant = make_plant(late)
    plant.reset(np.zeros(3))
    run = drive(cls(profile=PROFILE), plant, straight_plan(1.5))
    overshoot = run.path()[:, 0].max() - 1.5
    assert overshoot > 0.10
    assert any(t.vx < 0 for t in run.twists)
    assert abs(run.final[0] - 1.5) <= overshoot + 0.01
    assert abs(run.final[2]) < math.radians(10)
    assert [t.vx for t in run.twists if t.vx != 0][-1] < 0  # no walk forward again


def test_sub_dead_band_yaw_rates_turn_the_robot_on_a_wide_arc() -> None:
    """A 3 m radius arc at 0.25 m/s needs 0.083 rad/s, inside the robot's 0.15 rad/s yaw dead
    band: the modulated yaw rates keep it within 2 cm of the circle (1.6 cm; without
    ``modulate_yaw`` the pursuit's own feedback strays 2.6 cm)."""
    th = np.linspace(0, 0.6, 7)[1:]
    pts = np.column_stack([3.0 * np.sin(th), 3.0 * (1 - np.cos(th))])
    plan = Plan(odom_waypoints=pts, base_waypoints=pts, capture_odom_pose=np.zeros(3))
    controller = PurePursuitController(PurePursuitConfig(max_vx=0.25), profile=PROFILE)
    plant = make_plant(PROFILE)
    plant.reset(np.zeros(3))
    run = drive(controller, plant, plan)
    path = run.path()
    radius = np.hypot(path[:, 0], path[:, 1] - 3.0)
    assert np.abs(radius - 3.0).max() < 0.02
    assert 0 < max(abs(t.wz) for t in run.twists) < 0.3
