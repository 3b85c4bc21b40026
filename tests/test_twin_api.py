"""The G1 API rules the twin follows (pure): the API list generated from the pinned SDK, the FSM
transition rules, the speed limits and dead band, the stand height mapping."""

from __future__ import annotations

import pytest

from tests.twin_support import require_sdk
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.twin_api import (
    G1_SPEED_LIMITS,
    WALKING_FSM,
    LocoCode,
    fsm_transition_allowed,
    loco_apis,
    stand_height_m,
)


def test_the_api_list_is_what_the_pinned_sdks_loco_client_registers():
    require_sdk()
    from unitree_sdk2py.g1.loco import g1_loco_api as api

    apis = loco_apis()
    assert [a.id for a in apis] == [7001, 7002, 7003, 7004, 7005, 7006, *range(7101, 7107)]
    names = dict((a.id, a.name) for a in apis)
    assert names[api.ROBOT_API_ID_LOCO_SET_VELOCITY] == "SetVelocity"
    assert names[api.ROBOT_API_ID_LOCO_GET_STAND_HEIGHT] == "GetStandHeight"
    assert names[api.ROBOT_API_ID_LOCO_SET_ARM_TASK] == "SetArmTask"


def test_fsm_rules_need_a_standing_robot_before_walking_and_never_refuse_damp():
    # zero torque leads only to damp: ZeroTorque then 500 must not walk
    assert not fsm_transition_allowed(0, 500)
    assert fsm_transition_allowed(0, 1) and not fsm_transition_allowed(0, 706)
    # damp -> stand up -> walk, as Unitree's high-level example does
    assert not fsm_transition_allowed(1, 500)
    assert fsm_transition_allowed(1, 706) and fsm_transition_allowed(706, 500)
    assert fsm_transition_allowed(1, 702) and fsm_transition_allowed(702, 200)
    # a sitting robot stands up before it walks
    assert fsm_transition_allowed(500, 3) and not fsm_transition_allowed(3, 500)
    assert fsm_transition_allowed(3, 706)
    for state in (3, 4, 200, 500, 501, 702, 706, 801):
        assert fsm_transition_allowed(state, 1) and fsm_transition_allowed(state, 0)
    for walking in WALKING_FSM:
        assert all(fsm_transition_allowed(walking, w) for w in WALKING_FSM)
    assert not fsm_transition_allowed(500, 12345)  # unknown id
    assert LocoCode.INVALID_FSM_ID == 7302


def test_speed_limits_clip_and_the_dead_band_zeroes():
    lim = G1_SPEED_LIMITS
    assert lim.apply(Twist(2.0, -1.0, 3.0)) == Twist(0.8, -0.5, 1.0)
    assert lim.apply(Twist(0.1, 0.05, 0.1)) == Twist(0.0, 0.0, 0.0)  # hypot 0.112 < 0.19
    assert lim.apply(Twist(0.3, 0.0, 0.1)) == Twist(0.3, 0.0, 0.0)  # yaw alone in its band
    assert lim.apply(Twist(0.12, 0.12, 0.0)) == Twist(0.0, 0.0, 0.0)  # hypot 0.17 < 0.19
    assert lim.apply(Twist(0.15, 0.15, 0.0)) == Twist(0.15, 0.15, 0.0)  # hypot 0.21 walks


def test_stand_height_maps_the_sdks_extremes_to_the_range():
    assert stand_height_m((1 << 32) - 1) == pytest.approx(0.86)  # HighStand
    assert stand_height_m(0) == pytest.approx(0.70)  # LowStand
    assert stand_height_m(0.8) == pytest.approx(0.8)
