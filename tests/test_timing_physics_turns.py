"""The physics plant's standing robot stands still after a turn (issue 24's physics turns).

MuJoCo's soft friction lets a standing body's contacts creep under a steady tangential load: with
its default (``noslip_iterations=0``) the G1's soles slide about 4 mm/s after a turn and its
heading drifts about 1.6 deg/s, so a settled turn walks off its target while the robot waits for
the planner. A real G1 standing on StopMove does not rotate. The shipped plant runs MuJoCo's
no-slip solver: the soles hold, and what is left is the pelvis settling over its feet (under a
degree a second, fading). The follower judges a turn on a steady heading and keeps correcting
slowly in place while an arm brushes furniture (a touch there is no collision course).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np
import pytest

from tests.timing_support import Scripted, plain_episode, plain_world
from traj_vln_mj.control.controller import ControlInput, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.follower_controller import FollowerController
from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy, require_policy
from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.control.settle import SettleRule, heading_steady
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.robot import attach_robot
from traj_vln_mj.robot.physics_model import make_physics_ready

DT = 0.02  # s: one policy step per apply
SOLES = ("left_ankle_roll_link", "right_ankle_roll_link")


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 0.1])
    attach_robot(spec, {})
    make_physics_ready(spec)
    return spec.compile()


@pytest.fixture(scope="module")
def policy() -> OnnxPolicy:
    try:
        return OnnxPolicy()
    except LocomotionPolicyError as err:  # the physics extra is optional
        pytest.skip(str(err))


def _require_policy() -> None:
    try:
        require_policy()
    except LocomotionPolicyError as err:  # the physics extra is optional
        pytest.skip(str(err))


def _stand_after_turn(
    model: mujoco.MjModel, policy: OnnxPolicy, noslip: int
) -> tuple[float, float]:
    """Turn 1.5 s at 0.5 rad/s, then stand 2.5 s on a zero command; the soles' mean travel (mm)
    and the true heading change (deg) from 0.5 s to 2.5 s after the stop."""
    plant = PhysicsPlant(
        model,
        mujoco.MjData(model),
        config=PhysicsPlantConfig(noslip_iterations=noslip),
        policy=policy,
    )
    assert model.opt.noslip_iterations == noslip
    plant.reset(np.zeros(3))
    for _ in range(75):
        plant.apply(Twist(0.0, 0.0, 0.5), DT)
    for _ in range(25):
        plant.apply(Twist(), DT)
    ids = [model.body(n).id for n in SOLES]
    soles, yaws = [], []
    for _ in range(100):
        plant.apply(Twist(), DT)
        soles.append(plant.data.xpos[ids, :2].copy())
        yaws.append(float(plant.true_pose2d()[2]))
    steps = np.linalg.norm(np.diff(np.asarray(soles), axis=0), axis=-1)  # (99, 2) m
    assert not plant.fell
    return 1000.0 * float(steps.sum(axis=0).mean()), math.degrees(np.unwrap(yaws)[-1] - yaws[0])


def test_the_standing_robots_soles_hold_after_a_turn(
    model: mujoco.MjModel, policy: OnnxPolicy
) -> None:
    """Soft friction (noslip 0) slides the soles by millimetres and turns the robot by degrees
    over 2 s of standing (measured 6.7 mm, 2.4 deg); the shipped plant's soles move under 1 mm
    and it turns under 1.2 deg (0.4 mm, 0.85 deg: the pelvis settling over its feet)."""
    slid, turned = _stand_after_turn(model, policy, 0)
    assert slid > 3.0 and abs(turned) > 2.0, (slid, turned)
    slid, turned = _stand_after_turn(model, policy, PhysicsPlantConfig().noslip_iterations)
    assert slid < 1.0 and abs(turned) < 1.2, (slid, turned)


def test_a_negative_noslip_count_is_refused() -> None:
    with pytest.raises(ConfigError, match="noslip_iterations must be >= 0"):
        PhysicsPlantConfig(noslip_iterations=-1)


def test_a_heading_is_steady_while_the_yaw_stays_near_its_last_value() -> None:
    """Over the last hold_s (0.5 s): a yaw within ``within`` of the last sample is steady, one
    that crept 0.6 deg/s (slower than the settle rule's 0.02 rad/s) by 0.3 deg is not."""
    t = np.arange(0.0, 2.0, 0.1)
    creep = np.column_stack([t, 0 * t, 0 * t, np.radians(0.6) * t])
    assert SettleRule().settled(creep)  # slower than the settle rule's yaw rate
    assert not heading_steady(creep, within=np.radians(0.25), hold_s=0.5)  # 0.3 deg in 0.5 s
    assert heading_steady(creep, within=np.radians(0.35), hold_s=0.5)
    assert heading_steady(creep, within=np.radians(0.25), hold_s=0.3)  # 0.18 deg in 0.3 s
    steady = creep.copy()
    steady[-6:, 3] = steady[-6, 3] + np.radians([0.1, -0.1, 0.2, -0.2, 0.0, 0.05])
    assert heading_steady(steady, within=np.radians(0.25), hold_s=0.5)
    assert not heading_steady(np.zeros((0, 4)), within=1.0, hold_s=0.5)
    wrapped = np.array([[0.0, 0, 0, math.pi - 0.001], [0.1, 0, 0, -math.pi + 0.001]])
    assert heading_steady(wrapped, within=0.01, hold_s=0.5)  # across +-pi: 0.002 rad apart


#: A 15 degree turn left, a 90 degree turn right, then STOP.
TURNS = ["←", "→→→→→→", "STOP"]
#: Simulated seconds each planner call takes (the robot stands on a settled turn meanwhile).
LATENCY_S = 2.0


def _yaw_at(poses: np.ndarray, t: float) -> float:
    """The true yaw (rad, unwrapped) of the logged poses ``(t, x, y, yaw)`` at time ``t``."""
    return float(np.interp(t, poses[:, 0], np.unwrap(poses[:, 3])))


def test_the_shipped_follower_settles_and_holds_turns_on_the_physics_plant() -> None:
    """Each turn settles within max(2 deg, 5 %) of its commanded angle, and the robot still
    heads there when the next planner answer arrives, 2 s of standing later (before the fix,
    the sliding robot crept 3.4 deg off a settled 15 degree turn)."""
    _require_policy()
    world = plain_world("physics")
    try:
        result = run_episode(
            world,
            Scripted(TURNS),
            EpisodeConfig(max_calls=len(TURNS), planner_latency=str(LATENCY_S)),
            episode=plain_episode(),
            video=False,
        )
    finally:
        world.close()
    poses = np.asarray(result.poses, dtype=np.float64)
    checked = []
    for call, after in zip(result.calls, result.calls[1:], strict=False):
        if call.turn is None:
            continue
        commanded = call.turn["commanded_deg"]
        limit = max(2.0, 0.05 * abs(commanded))
        assert call.execution_start_s is not None and after.answer_time_s is not None
        target = _yaw_at(poses, call.execution_start_s) + math.radians(commanded)
        held = math.degrees(abs(_yaw_at(poses, after.answer_time_s) - target))
        checked.append((commanded, call.turn["error_deg"], held))
        assert call.turn["error_deg"] <= limit and held <= limit, checked
    # commanded from the capture-time yaw: the robot may have moved a little since
    np.testing.assert_allclose([c[0] for c in checked], [15.0, -90.0], atol=1.5)


def _hold_replies(yaw_deg_at: Callable[[float], float], seconds: float) -> list[Twist | None]:
    """FollowerController's replies to a 15 degree turn request whose odometry yaw is
    ``yaw_deg_at(t)`` and which the loop calls settled throughout, per 0.1 s period."""
    controller = FollowerController(profile=load_response_profile())
    controller.request_turn(TurnRequest(angle_rad=math.radians(15.0), from_yaw_rad=0.0))
    replies: list[Twist | None] = []
    for k in range(round(seconds / 0.1)):
        t = 0.1 * k
        pose = np.array([0.0, 0.0, math.radians(yaw_deg_at(t))])
        state = ControlInput(t_s=t, odom_pose=pose, body=None, settled=True)
        twist = controller.step(state)
        replies.append(twist)
        controller.sent(twist, 0.1)
        if twist is None:
            break
    return replies


def test_a_turn_is_judged_once_its_heading_is_steady() -> None:
    """At the target and steady: done after heading_hold_s (0.5 s) of holding still. Creeping
    0.9 deg/s (slower than the settle rule's 1.15 deg/s; 0.45 deg per hold, more than a quarter
    of the 1.2 deg correction threshold): held still (zero twists) until heading_wait_s (4 s),
    then the settled 3.6 deg miss is corrected (a turn back)."""
    steady = _hold_replies(lambda t: 15.0, 2.0)
    assert steady[-1] is None and all(r == Twist() for r in steady[:-1])
    assert 5 <= len(steady) - 1 <= 7  # about 0.5 s of holding still
    creeping = _hold_replies(lambda t: 15.0 + 0.9 * t, 4.5)
    first_move = next(i for i, r in enumerate(creeping) if r != Twist())
    assert all(r == Twist() for r in creeping[:first_move])
    assert 0.1 * first_move == pytest.approx(4.0, abs=0.15)
    move = creeping[first_move]
    assert move is not None and move.wz < 0  # back toward 15 deg


def _turn_against_furniture(gain: float, seconds: float = 60.0) -> tuple[float, int]:
    """FollowerController turning 30 degrees in place on a fake plant whose odometry yaw moves
    by the commanded ``wz * dt`` with no latency (the believed profile expects some, so the turn
    stops short and corrections follow); once the robot first holds still, its arm brushes a box
    every period and the yaw moves ``gain`` times the commanded. Returns the settled error (deg)
    and the number of corrections (runs of turning twists after the first hold)."""
    controller = FollowerController(profile=load_response_profile())
    controller.request_turn(TurnRequest(angle_rad=math.radians(30.0), from_yaw_rad=0.0))
    yaw, contacts, corrections, dt = 0.0, 0, 0, controller.dt
    held = moving = False
    for k in range(round(seconds / dt)):
        pose = np.array([0.0, 0.0, yaw])
        state = ControlInput(t_s=k * dt, odom_pose=pose, body=None, settled=True, contacts=contacts)
        twist = controller.step(state)
        if twist is None:
            return math.degrees(abs(math.radians(30.0) - yaw)), corrections
        controller.sent(twist, dt)
        turning = twist.wz != 0.0
        held = held or not turning
        corrections += int(held and turning and not moving)
        moving = turning
        yaw += (gain if held else 1.0) * twist.wz * dt
        contacts += int(held)  # touching from the first hold on
    raise AssertionError("the turn never finished")


def test_touching_furniture_while_turning_slowly_in_place_does_not_end_the_corrections() -> None:
    """A slow in-place correction that touches furniture but turns the robot is no collision
    course: the corrections go on until the turn settles within half the accepted
    max(2 deg, 5 %) (before, the first touching slow correction ended them, the turn left off by
    degrees). One that touches and gets nowhere (the body is held) ends them after
    ``max_touch_stalls`` (3) tries, not ``max_corrections`` (20)."""
    error, corrections = _turn_against_furniture(gain=0.5)
    assert error <= 1.0 and corrections >= 2, (error, corrections)
    error, corrections = _turn_against_furniture(gain=0.0)
    stalls = FollowerController.Config().max_touch_stalls
    assert stalls == 3 and corrections == stalls and error > 2.0, (error, corrections)


def test_a_touch_stall_count_below_one_is_refused() -> None:
    with pytest.raises(ConfigError, match="max_touch_stalls must be >= 1, got 0"):
        FollowerController.Config(max_touch_stalls=0)


def _turn_settling_back(keep: float, seconds: float = 60.0) -> tuple[float, int, float]:
    """FollowerController turning 30 degrees in place on a fake plant whose odometry yaw moves
    by the commanded ``wz * dt`` with no latency while turning, and, once the robot holds
    still, settles back (time constant 0.3 s) to keep ``keep`` of that move (the standing G1
    rotating back over its feet). Returns the settled error (deg), the number of corrections
    (moves after the first hold) and the time (s) until the turn is done."""
    controller = FollowerController(profile=load_response_profile())
    target = math.radians(30.0)
    controller.request_turn(TurnRequest(angle_rad=target, from_yaw_rad=0.0))
    dt = controller.dt
    yaw = move_start = rest = 0.0
    corrections, moving, held = 0, False, False
    for k in range(round(seconds / dt)):
        state = ControlInput(
            t_s=k * dt, odom_pose=np.array([0.0, 0.0, yaw]), body=None, settled=True
        )
        twist = controller.step(state)
        if twist is None:
            return math.degrees(abs(target - yaw)), corrections, k * dt
        controller.sent(twist, dt)
        turning = twist.wz != 0.0
        if turning and not moving:
            move_start = yaw
            corrections += int(held)
        if turning:
            yaw += twist.wz * dt
            rest = move_start + keep * (yaw - move_start)
        else:
            held = True
            yaw = rest + (yaw - rest) * math.exp(-dt / 0.3)
        moving = turning
    raise AssertionError("the turn never finished")


def test_corrections_are_sized_by_the_gain_the_last_one_showed() -> None:
    """A robot that keeps 60 % of each move once it stands: the second correction aims past the
    target by the gain the first showed (0.6), so the turn settles within the correction
    threshold (0.6 of the accepted 2 deg) after two corrections (aimed at the target each time,
    it takes three)."""
    error, corrections, _ = _turn_settling_back(0.6)
    assert error <= 1.2 and corrections == 2, (error, corrections)


def test_a_turn_accept_share_outside_zero_to_one_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"turn_accept_share must be in \(0, 1\], got 1.5"):
        FollowerController.Config(turn_accept_share=1.5)
