"""Sensor timing in the simulated plants: body_state() is the estimator's view (IMU and joint
states late and noisy), the truth stays separate. Acceptance (c): ignoring the IMU in base_T_cam
raises waypoint_error_m by at least 2 cm under the physics plant; (d): a 100 ms old IMU sample
raises its mean by at least 1 cm over a fresh one while walking (async planning, capture on the
move)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.timing_support import Scripted, plain_episode, plain_world
from traj_vln_mj.control.odometry import OdometryDrift
from traj_vln_mj.control.sensing import BodyEstimator, SensorTiming
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.robot.body_state import BodyState

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


def test_the_estimator_reports_late_interpolated_noisy_samples():
    est = BodyEstimator(SensorTiming(imu_latency_s=0.05, joint_latency_s=0.1))
    for k in range(11):  # roll = t rad, joint = 2t rad, every 0.1 s
        t = 0.1 * k
        est.record(t, BodyState(joint_positions={"j": 2 * t}, pelvis_roll=t))
    view = est.view(1.0)
    assert view.pelvis_roll == pytest.approx(0.95)  # interpolated between 0.9 and 1.0
    assert view.joint_positions["j"] == pytest.approx(1.8)
    assert est.truth().pelvis_roll == pytest.approx(1.0)
    noisy = BodyEstimator(SensorTiming(imu_noise_deg=0.5, seed=1))
    rolls = []
    for k in range(2000):
        noisy.record(0.01 * k, BodyState())
        rolls.append(noisy.view(0.01 * k).pelvis_roll)
    assert math.degrees(float(np.std(rolls))) == pytest.approx(0.5, rel=0.1)
    with pytest.raises(ConfigError, match="sensing.imu_latency_s"):
        SensorTiming(imu_latency_s=-0.1)


def test_the_response_plants_body_state_lags_its_truth():
    import dataclasses

    from traj_vln_mj.control.follower import Twist
    from traj_vln_mj.control.response import FreeFloorBase, ResponsePlant, load_response_profile

    profile = dataclasses.replace(load_response_profile(), sensing=SensorTiming(imu_latency_s=0.1))
    plant = ResponsePlant(FreeFloorBase(), profile)
    plant.reset(np.zeros(3))
    rolls = []
    for _ in range(30):
        plant.apply(Twist(0.4, 0.0, 0.0), 0.1)
        rolls.append(plant.true_body_state().pelvis_roll)
    assert plant.body_state().pelvis_roll == pytest.approx(rolls[-2])  # one period late
    assert plant.true_body_state().pelvis_roll != pytest.approx(rolls[-2])


def _physics_or_skip():
    pytest.importorskip("onnxruntime")
    from traj_vln_mj.control.locomotion import require_policy

    try:
        require_policy()
    except Exception as exc:  # the physics extra is optional
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def physics_world():
    _physics_or_skip()
    w = plain_world("physics")
    yield w
    w.close()


#: Walk toward floor points 1.2-2.5 m ahead, planning on the move (async, 0.4 s a stage).
WALK = {"stage1": ["↓"], "stage2": ("[0.5,0.5] [0.5,0.3] [0.5,0.2]",)}


def _walking_error(world) -> float:
    cfg = EpisodeConfig(planning="async", planner_latency="0.4", max_calls=10)
    result = run_episode(
        world,
        Scripted(WALK["stage1"], stage2=WALK["stage2"]),
        cfg,
        episode=plain_episode("plain_1"),
        start=(5.4, 5.4, -2.36),  # facing the room's diagonal: 7 m of free floor
        video=False,
    )
    return result.metrics.waypoint_error_m["mean"]


def test_ignoring_the_imu_and_an_old_imu_sample_are_exposed(physics_world, monkeypatch):
    plant = physics_world.plant
    monkeypatch.setattr(plant, "drift", OdometryDrift())  # odometry exact: the IMU's share only
    fresh = BodyEstimator(SensorTiming())
    monkeypatch.setattr(plant, "estimator", fresh)
    shipped = _walking_error(physics_world)
    monkeypatch.setattr(plant, "estimator", BodyEstimator(SensorTiming(imu_latency_s=0.1)))
    old_imu = _walking_error(physics_world)
    monkeypatch.setattr(plant, "estimator", fresh)
    upright = type(plant).capture_body_state

    def no_imu(self):
        body = upright(self)
        return BodyState(joint_positions=body.joint_positions, pelvis_height=body.pelvis_height)

    monkeypatch.setattr(type(plant), "capture_body_state", no_imu)
    ignored = _walking_error(physics_world)
    assert shipped <= 0.003
    assert ignored - shipped >= 0.02  # (c)
    assert old_imu - shipped >= 0.01  # (d)
