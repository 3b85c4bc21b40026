"""Capture-time state: frames carry their capture time, body state and odometry pose; the loop
deprojects with the capture-time base_T_cam and places waypoints from the capture-time pose.

Acceptance (a): placing waypoints with the pose at execution time instead of capture time,
under async planning with 1.5 s latency, is exposed by waypoint_error_m (>= 10 cm) while the
shipped loop stays within 3 cm; on the kinematic plant at latency 0 it is under 1 mm."""

from __future__ import annotations

import numpy as np
import pytest

from tests.timing_support import plain_episode, plain_world
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.conversation import Conversation
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.planners import make_planner

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


@pytest.fixture(scope="module")
def response_world():
    w = plain_world("response")
    yield w
    w.close()


def test_a_frame_carries_the_estimators_state_at_its_capture(response_world):
    w = response_world
    w.plant.reset(np.array([2.0, 2.0, 0.3]))
    for _ in range(12):
        w.plant.apply(Twist(0.4, 0.0, 0.2), 0.1)
    frame = w.frames.frame("head", depth=False)
    assert frame.time == pytest.approx(w.plant.time)
    assert np.allclose(frame.odometry_pose2d, w.plant.odometry())
    assert frame.body_state == w.plant.capture_body_state()
    assert frame.body_state.pelvis_roll != 0.0  # the swaying torso, as the IMU reports it
    w.plant.apply(Twist(0.4, 0.0, 0.2), 0.1)  # the robot moves on; the frame keeps its time
    assert not np.allclose(frame.odometry_pose2d, w.plant.odometry())


def test_waypoint_error_is_under_a_millimetre_on_the_kinematic_plant_without_latency():
    w = plain_world("kinematic")
    try:
        result = run_episode(
            w, make_planner("teacher"), EpisodeConfig(max_calls=6), episode=plain_episode()
        )
    finally:
        w.close()
    errors = [c.waypoint_error_m for c in result.calls if c.waypoint_error_m is not None]
    assert errors
    assert max(errors) < 1e-3
    assert result.metrics.waypoint_error_m["max"] < 1e-3
    for c in result.calls:  # turn and STOP calls have none
        if c.stage1_parsed != "LookDown":
            assert c.waypoint_error_m is None


def _async_error(world, monkeypatch=None) -> float:
    cfg = EpisodeConfig(planning="async", planner_latency="1.5", max_calls=14)
    result = run_episode(world, make_planner("teacher"), cfg, episode=plain_episode(), video=False)
    return result.metrics.waypoint_error_m["mean"]


def test_placing_waypoints_from_the_execution_time_pose_is_exposed(response_world, monkeypatch):
    shipped = _async_error(response_world)
    plant = response_world.plant
    monkeypatch.setattr(Conversation, "placement_pose", lambda self, down: plant.odometry())
    wrong = _async_error(response_world)
    assert shipped <= 0.03
    assert wrong >= 0.10
