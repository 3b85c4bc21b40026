"""The real-robot waypoint follower: limits, reaching, turning, against a unicycle integrator."""

import math

import numpy as np
import pytest

from traj_vln_mj.control import FollowerConfig, Twist, WaypointFollower, turn_twist
from traj_vln_mj.errors import ConfigError


def integrate(pose, twist: Twist, dt):
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            x + (c * twist.vx - s * twist.vy) * dt,
            y + (s * twist.vx + c * twist.vy) * dt,
            yaw + twist.wz * dt,
        ]
    )


def run(follower, pose, max_steps=2000):
    twists = []
    for _ in range(max_steps):
        t = follower.step(pose)
        if t is None:
            return pose, twists
        twists.append(t)
        pose = integrate(pose, t, follower.config.dt)
    raise AssertionError("follower did not finish")


def test_reaches_every_waypoint_in_order_within_tolerance():
    f = WaypointFollower(FollowerConfig(reach_tolerance=0.1))
    wps = np.array([[1.0, 0.0], [1.0, 1.0], [-0.5, 1.5]])
    f.set_waypoints(wps)
    pose, twists = run(f, np.zeros(3))
    assert f.done and f.reached == 3
    assert np.linalg.norm(pose[:2] - wps[-1]) <= 0.1 + 1e-9


def test_commands_respect_limits():
    cfg = FollowerConfig(max_vx=0.4, max_vy=0.2, max_wz=0.6)
    f = WaypointFollower(cfg)
    f.set_waypoints([[3.0, 2.0], [-2.0, -2.0]])
    _, twists = run(f, np.array([0.0, 0.0, 2.0]))
    assert max(abs(t.vx) for t in twists) <= 0.4 + 1e-12
    assert max(abs(t.vy) for t in twists) <= 0.2 + 1e-12
    assert max(abs(t.wz) for t in twists) <= 0.6 + 1e-12


def test_turns_in_place_toward_a_target_behind():
    f = WaypointFollower()
    f.set_waypoints([[-2.0, 0.0]])
    t = f.step(np.zeros(3))
    assert t.vx == 0.0 and abs(t.wz) == pytest.approx(f.config.max_wz)


def test_empty_or_nan_plan_is_done():
    f = WaypointFollower()
    f.set_waypoints(np.array([[np.nan, 1.0]]))
    assert f.done and f.step(np.zeros(3)) is None


def test_turn_twist_reaches_target_without_overshoot():
    cfg = FollowerConfig()
    yaw, target = 0.0, math.radians(45)
    for _ in range(100):
        t = turn_twist(yaw, target, cfg)
        if t is None:
            break
        yaw += t.wz * cfg.dt
        assert yaw <= target + 1e-9
    assert abs(yaw - target) <= cfg.turn_tolerance


def test_bad_config_is_rejected():
    with pytest.raises(ConfigError, match="max_vx"):
        FollowerConfig(max_vx=0)
