"""Unitree's controller in front of the walking policy: the physics plant's command front end
(the profile's dead band, lapse by command duration, speed limits and the latency the policy does
not add itself)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.front_end import POLICY_LATENCY_S, CommandFrontEnd, front_end_command
from traj_vln_mj.control.response import CommandResponse, load_response_profile

DT = 0.1


def test_the_front_end_adds_only_the_latency_the_policy_lacks():
    shipped = load_response_profile().command
    assert front_end_command(shipped).latency_s == pytest.approx(
        max(0.0, shipped.latency_s - POLICY_LATENCY_S)
    )
    short = dataclasses.replace(shipped, latency_s=0.1)
    assert front_end_command(short).latency_s == 0.0  # floored at 0


def test_front_end_timing_dead_band_and_limits_without_a_simulation():
    """Latency 0.3 s - 0.14 s = 0.16 s; a 1 s command lapses; 0.1 m/s is inside the 0.19 m/s
    dead band; 2 m/s and 3 rad/s are clipped to the 0.8 m/s and 1 rad/s limits."""
    fe = CommandFrontEnd(CommandResponse(latency_s=0.3))
    fe.send(Twist(0.4), 1.0, now=0.0)
    assert fe.target(0.15) == (0.0, 0.0, 0.0)
    assert fe.target(0.17) == (0.4, 0.0, 0.0)
    assert fe.target(1.15) == (0.4, 0.0, 0.0) and fe.target(1.17) == (0.0, 0.0, 0.0)
    fe.send(Twist(0.1), 1.0, now=2.0)
    assert fe.target(2.5) == (0.0, 0.0, 0.0)
    fe.send(Twist(2.0, 0.0, 3.0), 1.0, now=3.0)
    assert fe.target(3.5) == (0.8, 0.0, 1.0)


@pytest.fixture(scope="module")
def policy():
    pytest.importorskip("onnxruntime")
    from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy

    try:
        return OnnxPolicy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))


def _plant(policy, **config):
    import mujoco

    from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
    from traj_vln_mj.robot import attach_robot
    from traj_vln_mj.robot.physics_model import make_physics_ready

    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[60, 60, 0.1])
    attach_robot(spec, {})
    make_physics_ready(spec)
    model = spec.compile()
    plant = PhysicsPlant(
        model, mujoco.MjData(model), None, config=PhysicsPlantConfig(**config), policy=policy
    )
    plant.reset(np.zeros(3))
    return plant


def _travel(plant, twist: Twist, seconds: float) -> float:
    start = plant.true_pose2d()[:2]
    for _ in range(round(seconds / DT)):
        plant.apply(twist, DT)
    return float(np.linalg.norm(plant.true_pose2d()[:2] - start))


def test_a_command_inside_the_dead_band_does_not_move_the_robot(policy):
    """0.1 m/s for 3 s: the bare policy walks (about 0.064 m/s), with the front end the robot
    stands (the G1's dead band: 0.12 m/s did not move it)."""
    bare = _travel(_plant(policy, front_end=None), Twist(0.1), 3.0)
    fronted = _travel(_plant(policy), Twist(0.1), 3.0)
    assert bare > 0.1
    assert fronted < 0.02


def test_a_one_second_command_lapses(policy):
    """Move's non-continuous command (0.4 m/s for 1 s) then nothing: the robot walks, then
    stops within about a second of the lapse; a 4 s command keeps it walking."""
    plant = _plant(policy)
    plant.command(Twist(0.4), 1.0)
    xs = []
    for _ in range(40):
        plant.advance(DT)
        xs.append(plant.true_pose2d()[0])
    assert xs[14] > 0.15  # it walked
    assert abs(xs[-1] - xs[24]) < 0.03  # stopped by 2.5 s and stays
    held = _plant(policy)
    held.command(Twist(0.4), 4.0)
    for _ in range(40):
        held.advance(DT)
    assert held.true_pose2d()[0] - xs[-1] > 0.5
