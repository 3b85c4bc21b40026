"""Regulated pure pursuit and the unicycle MPC: their mathematics in a closed loop (no episode).

Straight line, quarter arc and a stop at a waypoint on the exact free-floor base (no profile) and
on the response plant of the shipped profile (the controller believes the same profile).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.controller_harness import drive, make_plant, straight_plan
from traj_vln_mj.control.controller import Plan, TurnRequest
from traj_vln_mj.control.path_controller import nearest_arc_length, point_at
from traj_vln_mj.control.pure_pursuit import (
    PurePursuitConfig,
    PurePursuitController,
    regulated_speed,
)
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError

pytest.importorskip("casadi")
from traj_vln_mj.control.mpc import MpcConfig, MpcController  # noqa: E402

PROFILE = load_response_profile()


def _arc_plan(radius: float = 1.0, n: int = 8) -> Plan:
    """Waypoints on a left quarter circle of ``radius`` from the origin (heading +x)."""
    th = np.linspace(0, math.pi / 2, n)[1:]
    pts = np.column_stack([radius * np.sin(th), radius * (1 - np.cos(th))])
    return Plan(odom_waypoints=pts, base_waypoints=pts, capture_odom_pose=np.zeros(3))


def test_polyline_arc_length_and_extension() -> None:
    """point_at walks the polyline by arc length and goes on along its last segment."""
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]])
    np.testing.assert_allclose(point_at(path, 0.5), [0.5, 0.0])
    np.testing.assert_allclose(point_at(path, 2.0), [1.0, 1.0])
    np.testing.assert_allclose(point_at(path, 3.5), [1.0, 2.5])
    assert nearest_arc_length(path, np.array([1.4, 1.2]), 0.0) == pytest.approx(2.2)
    # never behind the progress made
    assert nearest_arc_length(path, np.array([0.2, 0.1]), 1.5) == pytest.approx(1.5)


def test_regulated_speed_scales_with_radius_and_proximity() -> None:
    """RPP: v_max on wide arcs far away; times r / r_min on a tight arc; times d / d_approach near
    the end; never below the minimum speed."""
    cfg = PurePursuitConfig(max_vx=0.5, min_radius_m=0.9, approach_distance_m=0.6)
    assert regulated_speed(cfg, 0.5, 5.0, 0.0) == pytest.approx(0.5)
    assert regulated_speed(cfg, 1 / 0.45, 5.0, 0.0) == pytest.approx(0.25)
    assert regulated_speed(cfg, 0.0, 0.3, 0.0) == pytest.approx(0.25)
    assert regulated_speed(cfg, 0.0, 0.01, 0.2) == pytest.approx(0.2)


def test_pure_pursuit_config_refuses_bad_values() -> None:
    with pytest.raises(ConfigError, match="max_lookahead_m"):
        PurePursuitConfig(min_lookahead_m=1.0, max_lookahead_m=0.5)
    with pytest.raises(ConfigError, match="horizon"):
        MpcConfig(horizon=1)


def _controllers() -> list:
    return [
        pytest.param(PurePursuitController, id="pure-pursuit"),
        pytest.param(MpcController, id="mpc"),
    ]


@pytest.mark.parametrize("cls", _controllers())
@pytest.mark.parametrize("profile", [None, PROFILE], ids=["exact", "response"])
def test_straight_line_stops_at_the_waypoint(cls: type, profile: object) -> None:
    """A 1 m straight plan: the robot ends within 6 cm of the waypoint, on the line, without
    overshooting it by more than 3 cm (true pose on the response plant)."""
    plant = make_plant(profile)  # type: ignore[arg-type]
    plant.reset(np.zeros(3))
    run = drive(cls(profile=profile), plant, straight_plan(1.0))
    true = plant.true_pose2d()
    assert abs(true[0] - 1.0) < 0.06 and true[0] < 1.03
    assert abs(run.path()[:, 1]).max() < 0.05
    assert abs(true[2]) < math.radians(5)


@pytest.mark.parametrize("cls", _controllers())
@pytest.mark.parametrize("profile", [None, PROFILE], ids=["exact", "response"])
def test_quarter_arc_stays_on_the_circle(cls: type, profile: object) -> None:
    """A 1 m radius quarter arc: the path keeps within 6 cm of the circle and ends within 6 cm of
    (1, 1), turned left by 70-100 degrees."""
    plant = make_plant(profile)  # type: ignore[arg-type]
    plant.reset(np.zeros(3))
    run = drive(cls(profile=profile), plant, _arc_plan())
    path = run.path()
    radius = np.hypot(path[:, 0], path[:, 1] - 1.0)
    assert np.abs(radius - 1.0).max() < 0.06
    assert np.linalg.norm(run.final[:2] - (1.0, 1.0)) < 0.06
    assert 70 < math.degrees(run.final[2]) < 100


@pytest.mark.parametrize("cls", _controllers())
@pytest.mark.parametrize("profile", [None, PROFILE], ids=["exact", "response"])
def test_turn_request_within_tolerance(cls: type, profile: object) -> None:
    """A 30 degree turn request settles within max(2 deg, 5 %) (the turn threshold)."""
    plant = make_plant(profile)  # type: ignore[arg-type]
    plant.reset(np.zeros(3))
    run = drive(
        cls(profile=profile), plant, TurnRequest(angle_rad=math.radians(30), from_yaw_rad=0)
    )
    assert abs(math.degrees(run.final[2]) - 30) < 2.0
    assert all(t.vx == 0 and t.vy == 0 for t in run.twists)


def test_pure_pursuit_minimum_speed_is_above_the_believed_dead_band() -> None:
    """With a believed profile no moving command is inside its dead band but the stop's own
    (lowered so the predicted coast ends on the waypoint: the last 0.3 s of moving commands)."""
    controller = PurePursuitController(profile=PROFILE)
    plant = make_plant(PROFILE)
    plant.reset(np.zeros(3))
    run = drive(controller, plant, straight_plan(0.6))
    band = PROFILE.command.dead_band_linear
    moving = [t.vx for t in run.twists if t.vx > 0]
    assert len(moving) > 6 and min(moving[:-3]) >= controller.min_speed - 1e-9
    assert controller.min_speed == pytest.approx(1.3 * band)
