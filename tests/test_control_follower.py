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


def _distance_to_polyline(p, poly):
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def test_walks_the_waypoint_polyline_without_cutting_its_corners():
    """Around an L-shaped plan (a door jamb at the corner) every pose stays on the polyline
    from the start through the waypoints: turning happens at the corner, not 0.15 m before it."""
    f = WaypointFollower()
    wps = np.array([[0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0]])
    f.set_waypoints(wps)
    poly = np.vstack([[0.0, 0.0], wps])
    pose = np.zeros(3)
    worst, nearest_corner = 0.0, np.inf
    for _ in range(500):
        t = f.step(pose)
        if t is None:
            break
        pose = integrate(pose, t, f.config.dt)
        worst = max(worst, _distance_to_polyline(pose[:2], poly))
        nearest_corner = min(nearest_corner, float(np.linalg.norm(pose[:2] - wps[1])))
    assert f.done and np.linalg.norm(pose[:2] - wps[-1]) <= f.config.reach_tolerance
    assert worst <= 1e-6
    assert nearest_corner <= f.config.pass_tolerance


def test_straight_motion_keeps_its_direction_under_the_lateral_limit():
    """A waypoint 30 degrees to the side: vx and vy are scaled together to max_vy, so the base
    moves straight at it instead of arcing."""
    cfg = FollowerConfig(max_vx=0.5, max_vy=0.2)
    f = WaypointFollower(cfg)
    target = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    f.set_waypoints([target * 2.0])
    t = f.step(np.zeros(3))
    assert abs(t.vy) == pytest.approx(0.2)
    assert math.atan2(t.vy, t.vx) == pytest.approx(math.radians(30))
