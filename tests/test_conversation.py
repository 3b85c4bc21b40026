"""The two-stage Conversation on synthetic frames (no rendering): the outcomes it returns, the
parse-retry rule, a raising planner, and the deprojection of a pixel onto a flat floor checked
against the pinhole formula by hand (base frame, then odometry frame from the capture pose)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.conversation import (
    CallOutcome,
    CallRecord,
    Conversation,
    ConversationIO,
    PlannerRaisedError,
)
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig
from traj_vln_mj.sensors import Frame

W, H = 64, 48
K = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=W, height=H)
CAM_HEIGHT = 1.2
#: The down camera 1.2 m above the base origin looking straight down: optical x = -y_base,
#: optical y = -x_base, optical z = -z_base.
BASE_T_CAM = np.array(
    [[0.0, -1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, CAM_HEIGHT], [0, 0, 0, 1.0]]
)
CAPTURE_POSE = np.array([1.0, 2.0, math.pi / 2])


class _Cameras:
    def base_T_cam(self, camera, body=None):
        return BASE_T_CAM


class _IO(ConversationIO):
    def __init__(self, down: bool = True) -> None:
        self.down = down
        self.paid: list[tuple[int, int, int]] = []

    def capture(self, camera, *, depth):
        if depth and not self.down:
            return None
        return Frame(
            camera=camera,
            rgb=np.zeros((H, W, 3), np.uint8),
            depth=np.full((H, W), CAM_HEIGHT, np.float32),
            intrinsics=K,
            time=3.0 if depth else 2.0,
            odometry_pose2d=CAPTURE_POSE,
        )

    def pay_latency(self, call, stage, attempt, wall_s):
        self.paid.append((call, stage, attempt))
        return 0.5


class _Planner:
    name = "scripted"
    images = ImageConfig(history_count=2, history_size=(32, 32), current_size=(64, 48))
    coord_scale = 1.0
    execution = ExecutionMode.TRAJECTORY

    def __init__(self, stage1, stage2=()):
        self.answers1, self.answers2 = list(stage1), list(stage2)

    def reset(self, instruction):
        pass

    def stage1(self, request):
        answer = self.answers1.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    def stage2(self, request):
        return self.answers2.pop(0)


def _conversation(planner, io=None, retries=2):
    return Conversation(
        planner,
        io or _IO(),
        instruction="walk ahead",
        cameras=_Cameras(),
        intrinsics_mounts=None,
        forward_camera="neck",
        down_camera="head",
        max_parse_retries=retries,
    )


def test_stop_and_turn_are_stage_one_outcomes():
    conv = _conversation(_Planner(["STOP", "←←"]))
    stop = conv.call(CallRecord(index=0, pose_before=[0, 0, 0]))
    record = CallRecord(index=1, pose_before=[0, 0, 0])
    turn = conv.call(record)
    assert stop.outcome is CallOutcome.STOP and turn.outcome is CallOutcome.TURN
    assert record.stage1_parsed == "Turn(2)" and record.capture_time_s == 2.0
    assert math.isclose(turn.action.angle_rad, math.radians(30.0))
    assert len(conv.history) == 2  # each forward view joins the history


def test_malformed_answers_are_retried_then_counted_as_a_parse_failure():
    io = _IO()
    conv = _conversation(_Planner(["what?", 42, "STOP"]), io)
    record = CallRecord(index=0, pose_before=[0, 0, 0])
    assert conv.call(record).outcome is CallOutcome.STOP
    assert record.attempts == 3 and conv.parse_failures == 2
    assert io.paid == [(0, 1, 1), (0, 1, 2), (0, 1, 3)]  # every attempt pays its latency
    assert [e["latency_s"] for e in record.latency] == [0.5, 0.5, 0.5]
    assert record.stage_attempts() == {"stage1": 3}

    conv = _conversation(_Planner(["no", "no"]), retries=1)
    record = CallRecord(index=0, pose_before=[0, 0, 0])
    assert conv.call(record).outcome is CallOutcome.PARSE_FAILURE
    assert record.error.startswith("PlanParseError: ") and record.error_type == "PlanParseError"


def test_a_raising_planner_becomes_planner_raised_error():
    conv = _conversation(_Planner([RuntimeError("boom")]))
    with pytest.raises(PlannerRaisedError) as info:
        conv.call(CallRecord(index=0, pose_before=[0, 0, 0]))
    assert isinstance(info.value.original, RuntimeError)


def test_a_trajectory_is_deprojected_on_the_floor_and_placed_from_the_capture_pose():
    conv = _conversation(_Planner(["↓"], ["[0.25,0.75] [0.5,0.5]"]))
    record = CallRecord(index=0, pose_before=[0, 0, 0])
    answer = conv.call(record)
    assert answer.outcome is CallOutcome.TRAJECTORY
    uv = np.array([[0.25 * W - 0.5, 0.75 * H - 0.5], [0.5 * W - 0.5, 0.5 * H - 0.5]])
    # the pinhole ray scaled to the depth, rotated into the base frame: x = -(v - cy) / fy * d
    # (the depth map is float32: 1e-6 m tolerance)
    d = CAM_HEIGHT
    base = np.column_stack([-(uv[:, 1] - K.cy) / K.fy * d, -(uv[:, 0] - K.cx) / K.fx * d])
    np.testing.assert_allclose(np.asarray(record.waypoints_base)[:, :2], base, atol=1e-6)
    np.testing.assert_allclose(np.asarray(record.waypoints_base)[:, 2], 0.0, atol=1e-6)
    # odometry = capture pose (1, 2, 90 deg) applied: x_odom = 1 - y_base, y_odom = 2 + x_base
    odom = np.column_stack([1.0 - base[:, 1], 2.0 + base[:, 0]])
    np.testing.assert_allclose(np.asarray(record.waypoints_world)[:, :2], odom, atol=1e-6)
    np.testing.assert_allclose(answer.waypoints.uv, uv, atol=1e-6)
    assert record.down_capture_time_s == 3.0 and record.base_T_cam == BASE_T_CAM.tolist()
    assert answer.waypoints.ok.tolist() == [True, True] and record.skipped_pixels == 0


def test_no_down_frame_ends_the_call_empty_with_the_reason():
    conv = _conversation(_Planner(["↓"]), _IO(down=False))
    record = CallRecord(index=0, pose_before=[0, 0, 0])
    assert conv.call(record).outcome is CallOutcome.EMPTY
    assert "no head frame" in record.error
