"""Drifting odometry: zero drift is the truth, the random walk grows as its rates say, seeded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.control.odometry import (
    OdometryDrift,
    OdometryDriftConfig,
    compose_pose2d,
    relative_pose2d,
)
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError


def _path(n: int = 200, step: float = 0.05) -> np.ndarray:
    """A curving walk: (n + 1, 3) true poses, ``step`` m per update."""
    poses = [np.array([1.0, -2.0, 0.3])]
    for k in range(n):
        poses.append(compose_pose2d(poses[-1], np.array([step, 0.0, 0.02 * math.sin(k / 9)])))
    return np.array(poses)


def test_relative_and_compose_are_inverse():
    a, b = np.array([1.0, 2.0, 0.7]), np.array([-0.5, 3.0, -2.9])
    np.testing.assert_allclose(compose_pose2d(a, relative_pose2d(a, b)), b, atol=1e-12)


def test_zero_drift_gives_the_truth_exactly():
    odo = OdometryDrift(OdometryDriftConfig())
    path = _path()
    odo.reset(path[0])
    for pose in path[1:]:
        np.testing.assert_array_equal(odo.update(pose, 0.1), pose)


def test_position_error_grows_with_the_square_root_of_the_distance():
    """Straight 10 m walks: the lateral error's std is position_rw * sqrt(10) (no yaw drift)."""
    rate, n, step = 0.03, 100, 0.1
    errors = []
    for seed in range(300):
        odo = OdometryDrift(OdometryDriftConfig(position_rw=rate, seed=seed))
        odo.reset(np.zeros(3))
        for k in range(1, n + 1):
            est = odo.update(np.array([k * step, 0.0, 0.0]), 0.1)
        errors.append(est[:2] - (n * step, 0.0))
    std = np.std(np.array(errors), axis=0)
    np.testing.assert_allclose(std, rate * math.sqrt(n * step), rtol=0.15)


def test_yaw_error_grows_with_time_and_turns_later_steps():
    rate, seconds, dt = 0.01, 100.0, 0.5
    yaw_errors = []
    for seed in range(300):
        odo = OdometryDrift(OdometryDriftConfig(yaw_rw_per_s=rate, seed=seed))
        odo.reset(np.zeros(3))
        for _ in range(round(seconds / dt)):
            est = odo.update(np.zeros(3), dt)
        yaw_errors.append(est[2])
    assert np.std(yaw_errors) == pytest.approx(rate * math.sqrt(seconds), rel=0.15)
    # a heading error bends the estimate of a straight walk (position error without position_rw)
    odo = OdometryDrift(OdometryDriftConfig(yaw_rw_per_m=0.05, seed=3))
    odo.reset(np.zeros(3))
    for k in range(1, 101):
        est = odo.update(np.array([0.1 * k, 0.0, 0.0]), 0.1)
    assert abs(est[1]) > 0.01


def test_seeded_and_reset_restarts_the_noise():
    cfg = OdometryDriftConfig(position_rw=0.05, yaw_rw_per_m=0.02, yaw_rw_per_s=0.01, seed=7)
    path = _path(50)
    runs = []
    odo = OdometryDrift(cfg)
    for _ in range(2):
        odo.reset(path[0])
        runs.append(np.array([odo.update(p, 0.1) for p in path[1:]]))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert np.abs(runs[0] - path[1:]).max() > 1e-3
    other = OdometryDrift(OdometryDriftConfig(position_rw=0.05, seed=8))
    other.reset(path[0])
    assert not np.allclose([other.update(p, 0.1) for p in path[1:]], runs[0])


@pytest.mark.parametrize("field", ["position_rw", "yaw_rw_per_m", "yaw_rw_per_s"])
def test_negative_rates_are_refused_naming_the_field(field):
    with pytest.raises(ConfigError, match=field):
        OdometryDriftConfig(**{field: -0.1})


def test_response_plant_odometry_drifts_and_metrics_keep_the_truth():
    """The response plant's odometry is the drifting estimate; its true pose is the body's."""
    from traj_vln_mj.control.follower import Twist
    from traj_vln_mj.control.response import FreeFloorBase, ResponsePlant, ResponseProfile

    plant = ResponsePlant(
        FreeFloorBase(), ResponseProfile(odometry=OdometryDriftConfig(position_rw=0.05, seed=1))
    )
    plant.reset(np.zeros(3))
    for _ in range(100):
        plant.apply(Twist(0.4), 0.1)
    truth, odom = plant.true_pose2d(), plant.odometry()
    assert truth[0] > 2.0
    assert 1e-3 < np.linalg.norm(truth[:2] - odom[:2]) < 0.5
    plant_exact = ResponsePlant(FreeFloorBase(), ResponseProfile())
    plant_exact.reset(np.zeros(3))
    for _ in range(30):
        plant_exact.apply(Twist(0.4), 0.1)
    np.testing.assert_array_equal(plant_exact.odometry(), plant_exact.true_pose2d())


def test_physics_plant_odometry_drifts_from_its_truth():
    """The physics plant reads its true pelvis pose through the same drift (rates 0: truth)."""
    pytest.importorskip("onnxruntime")
    import mujoco

    from traj_vln_mj.control.follower import Twist
    from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy
    from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
    from traj_vln_mj.robot import attach_robot
    from traj_vln_mj.robot.physics_model import make_physics_ready

    try:
        policy = OnnxPolicy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[30, 30, 0.1])
    attach_robot(spec, {})
    make_physics_ready(spec)
    model = spec.compile()
    gaps = {}
    for name, drift in (
        ("drift", OdometryDriftConfig(position_rw=0.05, yaw_rw_per_s=0.01, seed=2)),
        ("exact", OdometryDriftConfig()),
    ):
        plant = PhysicsPlant(
            model, mujoco.MjData(model), config=PhysicsPlantConfig(odometry=drift), policy=policy
        )
        plant.reset(np.zeros(3))
        np.testing.assert_array_equal(plant.odometry(), plant.true_pose2d())
        for _ in range(30):
            step = plant.apply(Twist(0.4), 0.1)
        np.testing.assert_array_equal(step.pose2d, plant.odometry())
        gaps[name] = float(np.linalg.norm(plant.odometry()[:2] - plant.true_pose2d()[:2]))
    assert gaps["exact"] == 0.0 and gaps["drift"] > 1e-3
    assert PhysicsPlantConfig().odometry == load_response_profile().odometry
