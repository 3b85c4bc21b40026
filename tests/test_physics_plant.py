"""The physics plant on a flat floor: standing, tracking, random twists, collisions, falls."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from traj_vln_mj.control.base import SimulatedPlant  # noqa: E402
from traj_vln_mj.control.follower import FollowerConfig, Twist  # noqa: E402
from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy  # noqa: E402
from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig  # noqa: E402
from traj_vln_mj.geometry import rot_z, rpy_to_matrix, wrap_angle  # noqa: E402
from traj_vln_mj.robot import G1, attach_robot  # noqa: E402
from traj_vln_mj.robot.physics_model import add_obstacle_boxes, make_physics_ready  # noqa: E402
from traj_vln_mj.scene.walkable import WalkableGrid  # noqa: E402

DT = 0.1  # the follower's control period (s)


@pytest.fixture(scope="module")
def policy():
    try:
        return OnnxPolicy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))


def _plant(policy, *, wall_x: float | None = None, walkable=None, **config) -> PhysicsPlant:
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[60, 60, 0.1])
    if wall_x is not None:  # a 0.2 m thick wall across the path, from cells of 0.05 m
        blocked = np.zeros((80, 80), bool)
        blocked[:, 40:44] = True
        add_obstacle_boxes(
            spec,
            blocked,
            origin_xy=np.array([wall_x - 40 * 0.05 + 0.025, -2.0]),
            resolution=0.05,
            z_range=(0.05, 1.4),
        )
    attach_robot(spec, {})
    make_physics_ready(spec)
    model = spec.compile()
    return PhysicsPlant(
        model,
        mujoco.MjData(model),
        walkable,
        config=PhysicsPlantConfig(**config),
        policy=policy,
    )


@pytest.fixture(scope="module")
def plant(policy) -> PhysicsPlant:
    return _plant(policy)


def _run(plant: PhysicsPlant, twist: Twist, seconds: float) -> list:
    steps = []
    for _ in range(round(seconds / DT)):
        steps.append(plant.apply(twist, DT))
    return steps


def test_is_a_simulated_plant_and_reset_restarts_time(plant):
    assert isinstance(plant, SimulatedPlant)
    plant.reset(np.array([1.0, -2.0, 0.5]))
    assert plant.time == 0.0 and plant.collisions == 0 and not plant.fell
    np.testing.assert_allclose(plant.odometry(), (1.0, -2.0, 0.5), atol=1e-9)  # placed exactly
    np.testing.assert_array_equal(plant.odometry(), plant.true_pose2d())


def test_stands_ten_seconds(plant):
    """Zero command for 10 s: no fall, no collision, the pelvis near 0.766 m, hardly any drift."""
    plant.reset(np.zeros(3))
    start = plant.odometry()
    steps = _run(plant, Twist(), 10.0)
    assert not any(s.fell for s in steps) and plant.collisions == 0
    assert plant.time == pytest.approx(10.0)
    assert math.hypot(*(plant.odometry()[:2] - start[:2])) < 0.05
    state = plant.body_state()
    assert 0.74 < state.pelvis_height < 0.79
    assert abs(state.pelvis_roll) < math.radians(3) and abs(state.pelvis_pitch) < math.radians(5)


def test_tracks_forward_speed_after_standing(plant):
    """Stand 10 s, then 0.4 m/s forward: once settled (after 3 s) the speed is within 25 %."""
    plant.reset(np.array([0.0, 0.0, 0.7]))
    _run(plant, Twist(), 10.0)
    _run(plant, Twist(0.4, 0.0, 0.0), 3.0)
    a = plant.odometry()
    steps = _run(plant, Twist(0.4, 0.0, 0.0), 6.0)
    b = plant.odometry()
    heading = np.array([math.cos(0.7), math.sin(0.7)])
    speed = float((b[:2] - a[:2]) @ heading) / 6.0
    assert not any(s.fell for s in steps)
    assert speed == pytest.approx(0.4, rel=0.25)


def test_tracks_yaw_rate(plant):
    """0.5 rad/s in place: once settled the yaw rate is within 20 %."""
    plant.reset(np.zeros(3))
    _run(plant, Twist(), 2.0)
    _run(plant, Twist(0.0, 0.0, 0.5), 3.0)
    yaw0 = plant.odometry()[2]
    turned = 0.0
    for _ in range(40):
        plant.apply(Twist(0.0, 0.0, 0.5), DT)
        yaw1 = plant.odometry()[2]
        turned += wrap_angle(yaw1 - yaw0)
        yaw0 = yaw1
    assert turned / 4.0 == pytest.approx(0.5, rel=0.2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_survives_random_twists_within_the_follower_limits(plant, seed):
    """60 s of random twists (held 0.3-3 s, some stops) within the follower's limits: no fall."""
    limits = FollowerConfig()
    rng = np.random.default_rng(seed)
    plant.reset(np.zeros(3))
    tilt = 0.0
    while plant.time < 60.0:
        if rng.random() < 0.2:
            twist = Twist()
        else:
            twist = Twist(
                rng.uniform(limits.min_vx, limits.max_vx),
                rng.uniform(-limits.max_vy, limits.max_vy),
                rng.uniform(-limits.max_wz, limits.max_wz),
            )
        for _ in range(int(rng.integers(3, 30))):
            step = plant.apply(twist, DT)
            assert not step.fell, f"fell at t = {plant.time:.1f} s"
            tilt = max(tilt, plant.torso_tilt())
    assert plant.collisions == 0
    assert tilt < math.radians(20)


def test_body_state_is_the_pelvis_attitude_in_its_yaw_frame(plant):
    """While walking: rot_z(yaw) rpy(roll, pitch, 0) is the pelvis rotation; joints are qpos."""
    plant.reset(np.array([0.0, 0.0, 1.0]))
    rolls = []
    for _ in range(30):
        plant.apply(Twist(0.4, 0.0, 0.3), DT)
        state = plant.true_body_state()  # body_state() is the estimator's (late, noisy) view
        rolls.append(state.pelvis_roll)
        yaw = plant.true_pose2d()[2]  # the truth (odometry drifts)
        pelvis = plant.model.body(G1.ROOT_BODY).id
        world_R_pelvis = plant.data.xmat[pelvis].reshape(3, 3)
        rebuilt = rot_z(yaw) @ rpy_to_matrix((state.pelvis_roll, state.pelvis_pitch, 0.0))
        np.testing.assert_allclose(rebuilt, world_R_pelvis, atol=1e-9)
        assert state.pelvis_height == pytest.approx(plant.data.xpos[pelvis, 2])
    assert set(state.joint_positions) == set(G1.JOINT_NAMES)
    knee = plant.model.joint("left_knee_joint")
    assert state.joint_positions["left_knee_joint"] == plant.data.qpos[knee.qposadr[0]]
    assert np.ptp(rolls) > math.radians(1)  # the pelvis really sways


def test_partial_periods_carry_over(plant):
    """Control periods that are not whole policy steps: the remainder is simulated later."""
    plant.reset(np.zeros(3))
    plant.apply(Twist(), 0.05)
    assert plant.time == pytest.approx(0.04)
    plant.apply(Twist(), 0.05)
    assert plant.time == pytest.approx(0.10)


def test_wall_stops_the_body_and_counts_collisions(policy):
    """A collision box 1.5 m ahead: walking into it, the body stops before it (no tunnelling)
    and the periods of contact count as collisions; the robot does not pass the wall."""
    plant = _plant(policy, wall_x=1.5)
    plant.reset(np.zeros(3))
    _run(plant, Twist(0.4, 0.0, 0.0), 12.0)
    assert plant.collisions > 0 and plant.contact_collisions == plant.collisions
    assert plant.true_pose2d()[0] < 1.5 - 0.05


def test_grid_guard_keeps_the_base_on_the_free_grid(policy):
    """No physical wall, a grid free only for x < 1: forward commands stop at the grid edge."""
    free = np.zeros((41, 81), bool)
    free[:, :41] = True  # x in [-1, 1]
    grid = WalkableGrid(resolution=0.05, origin=np.array([-1.0, -1.0]), free=free)
    plant = _plant(policy, walkable=grid)
    plant.reset(np.array([0.0, 0.0, 0.0]))
    _run(plant, Twist(0.4, 0.0, 0.0), 8.0)
    assert plant.grid_collisions > 0
    assert plant.true_pose2d()[0] < 1.0 + 0.1  # stopping overshoot of the walking body


def test_falls_are_reported_and_stay_reported(policy):
    """Pushed hard sideways the robot falls: PlantStep.fell, and it stays set."""
    plant = _plant(policy)
    plant.reset(np.zeros(3))
    torso = plant.model.body(G1.TORSO_BODY).id
    plant.data.xfrc_applied[torso, 1] = 400.0
    steps = _run(plant, Twist(), 2.0)
    plant.data.xfrc_applied[:] = 0.0
    assert steps[-1].fell and plant.fell
    assert plant.apply(Twist(), DT).fell
    plant.reset(np.zeros(3))
    assert not plant.fell


def test_fall_thresholds_come_from_the_config(policy):
    """A standing robot is 'fallen' when the pelvis threshold is above its height."""
    plant = _plant(policy, fall_height=0.9)
    plant.reset(np.zeros(3))
    assert plant.apply(Twist(), DT).fell
