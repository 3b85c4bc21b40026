"""A control bug the kinematic plant hides and the response plant exposes: a follower that slows
to any small speed near a waypoint commands speeds inside the G1's dead band and never gets
there; the shipped follower's minimum effective speed (re-sent every period) does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from traj_vln_mj.control.follower import FollowerConfig, WaypointFollower
from traj_vln_mj.control.odometry import OdometryDriftConfig
from traj_vln_mj.control.response import (
    CommandResponse,
    FreeFloorBase,
    ResponsePlant,
    ResponseProfile,
    Tracking,
    load_response_profile,
)

#: The real response (shipped profile, no drift: the follower's own error only).
REAL = dataclasses.replace(load_response_profile(), odometry=OdometryDriftConfig())
#: What the kinematic plant does: every twist at once and exactly.
INSTANT = ResponseProfile(
    command=CommandResponse(latency_s=0, dead_band_linear=0, dead_band_yaw=0, start_hold_s=0),
    tracking=Tracking(
        gain_vx=1,
        gain_vy=1,
        gain_wz=1,
        tau_rise_s=1e-4,
        tau_stop_s=1e-4,
        accel_linear=1e6,
        accel_yaw=1e6,
    ),
    substep_s=1e-3,
)

#: A new plan whose first waypoint is 18 mm ahead (where the last plan left the robot; a follower
#: slowing to reach it in one period commands 0.18 m/s, inside the 0.19 m/s dead band).
PLAN = np.array([[0.018, 0.0], [0.6, 0.0], [0.6, 0.5]])


def _follow(profile: ResponseProfile, config: FollowerConfig, periods: int = 200):
    plant = ResponsePlant(FreeFloorBase(), profile)
    plant.reset(np.zeros(3))
    follower = WaypointFollower(config)
    follower.set_waypoints(PLAN)
    speeds = []
    for _ in range(periods):
        twist = follower.step(plant.odometry())
        if twist is None:
            break
        speeds.append(float(np.hypot(twist.vx, twist.vy)))
        plant.apply(twist, config.dt)
    return follower, plant, speeds


def test_the_kinematic_plant_hides_a_follower_that_commands_inside_the_dead_band():
    slow = FollowerConfig(min_speed=0.0)  # slows to any small speed near a waypoint
    follower, _, _ = _follow(INSTANT, slow)
    assert follower.done


def test_the_response_plant_exposes_it():
    slow = FollowerConfig(min_speed=0.0)
    follower, plant, speeds = _follow(REAL, slow)
    assert not follower.done and follower.reached == 0  # 20 s later: not one waypoint
    assert np.linalg.norm(plant.true_pose2d()[:2]) == 0.0  # it never moved
    assert max(speeds) < REAL.command.dead_band_linear  # every command inside the dead band


@pytest.mark.parametrize("profile", [INSTANT, REAL], ids=["kinematic", "response"])
def test_the_shipped_follower_reaches_the_plan_on_both(profile):
    config = FollowerConfig()
    assert config.min_speed > REAL.command.dead_band_linear
    follower, plant, speeds = _follow(profile, config)
    assert follower.done
    assert np.linalg.norm(plant.true_pose2d()[:2] - PLAN[-1]) <= config.reach_tolerance + 0.05
    moving = [v for v in speeds if v > 0]  # (0: turning in place at the corner)
    assert min(moving) >= config.min_speed - 1e-12
