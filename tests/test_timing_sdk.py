"""On the robot: the SDK base keeps a short history of odometry and lowstate and interpolates
them at a frame's timestamp (numerically, without DDS: the samples are put in its history)."""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import numpy as np
import pytest

from tests.twin_support import require_sdk
from traj_vln_mj.control.sdk_base import Odometry, SdkBase, _keep
from traj_vln_mj.control.sensing import HISTORY_S
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1


def _odom(x: float, yaw: float) -> Odometry:
    return Odometry(
        pose2d=np.array([x, 0.0, yaw]),
        velocity=np.zeros(3),
        yaw_speed=0.0,
        body_height=0.78,
        rpy=np.zeros(3),
        stamp=0.0,
    )


def _base() -> SdkBase:
    """An SdkBase with no DDS behind it: only its state history (the episode frame = odometry)."""
    base = SdkBase.__new__(SdkBase)
    base._lock = threading.Lock()
    base._odom = base._low = None
    base._odom_at = 0.0
    base._odom_history, base._low_history = deque(), deque()
    base._origin = base._origin_odom = np.zeros(3)
    base._t0 = 100.0
    base.poll = lambda: None  # no DDS cache to take samples from
    return base


def test_the_state_at_a_frames_time_is_interpolated_between_the_samples_around_it():
    require_sdk()
    from traj_vln_mj.control.sdk_base import encode_lowstate

    base = _base()
    for k in range(5):  # samples at base times 0.0, 0.1, ..., 0.4 (arrival = t0 + t)
        t = 0.1 * k
        base._odom_history.append((base._t0 + t, _odom(1.0 * t, math.radians(10) * t)))
        joints = {name: 0.5 * t for name in G1.JOINT_NAMES}
        body = BodyState(joint_positions=joints, pelvis_roll=0.2 * t, pelvis_pitch=-0.1 * t)
        base._low_history.append((base._t0 + t, encode_lowstate(body, yaw=0.0)))
    body, pose = base.state_at(0.25)
    assert pose == pytest.approx([0.25, 0.0, math.radians(2.5)], abs=1e-9)
    assert body.pelvis_roll == pytest.approx(0.05, abs=1e-6)
    assert body.pelvis_pitch == pytest.approx(-0.025, abs=1e-6)
    assert body.joint_positions["left_knee_joint"] == pytest.approx(0.125, abs=1e-6)
    assert body.pelvis_height == pytest.approx(0.78)
    _, late = base.state_at(9.0)  # past the history: the newest sample
    assert late[0] == pytest.approx(0.4)


def test_the_history_keeps_about_one_second_and_maps_system_time_onto_the_base_clock():
    history: deque = deque()
    for k in range(300):
        _keep(history, 0.01 * k, k)
    assert history[-1][0] - history[0][0] <= HISTORY_S + 0.011
    assert history[-1][1] == 299
    base = _base()
    base._t0 = time.monotonic() - 5.0  # reset 5 s ago
    assert base.time_of_epoch(time.time() - 1.0) == pytest.approx(4.0, abs=0.05)
