"""The two planning modes and the one settle rule: sync stops and settles before every capture
(at latency 0 too); async follows the whole current plan while the next call is pending, a turn
preempts it and a STOP ends the episode where the robot is."""

from __future__ import annotations

import numpy as np
import pytest

from tests.timing_support import Scripted, plain_episode, plain_world
from traj_vln_mj.control.settle import SettleRule
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.planners import make_planner

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


def _rows(speeds, dt=0.1, yaw_rates=None):
    """Odometry rows (t, x, y, yaw) moving at ``speeds`` (m/s) along x, turning at yaw_rates."""
    yaw_rates = yaw_rates or [0.0] * len(speeds)
    rows = [(0.0, 0.0, 0.0, 0.0)]
    for v, w in zip(speeds, yaw_rates, strict=True):
        t, x, y, yaw = rows[-1]
        rows.append((t + dt, x + v * dt, y, yaw + w * dt))
    return rows


def test_settled_means_below_both_thresholds_for_the_whole_hold():
    rule = SettleRule()
    assert rule.settled(_rows([0.3] * 5 + [0.01] * 5))  # 0.5 s below 0.02 m/s
    assert not rule.settled(_rows([0.3] * 5 + [0.01] * 4))  # only 0.4 s
    assert not rule.settled(_rows([0.01] * 4 + [0.03] + [0.01] * 4))  # 0.03 m/s inside it
    assert not rule.settled(_rows([0.0] * 10, yaw_rates=[0.0] * 6 + [0.03] * 4))
    assert rule.settled(_rows([0.0] * 10, yaw_rates=[0.019] * 10))


@pytest.fixture(scope="module")
def response_world():
    w = plain_world("response")
    yield w
    w.close()


def _speeds_before(result, t_end, hold):
    odo = result.odometry
    m = (odo[:, 0] >= t_end - hold - 1e-6) & (odo[:, 0] <= t_end + 1e-6)
    rows = odo[m]
    dt = np.diff(rows[:, 0])
    v = np.hypot(np.diff(rows[:, 1]), np.diff(rows[:, 2]))[dt > 0] / dt[dt > 0]
    return v


def test_sync_settles_before_every_capture_even_without_latency(response_world):
    rule = SettleRule()
    result = run_episode(
        response_world,
        make_planner("teacher"),
        EpisodeConfig(max_calls=8),
        episode=plain_episode(),
        video=False,
    )
    moved_before = 0
    for prev, call in zip(result.calls, result.calls[1:], strict=False):
        v = _speeds_before(result, call.capture_time_s, rule.hold_s)
        waited = call.capture_time_s - prev.execution_end_s if prev.execution_end_s else 0
        assert np.all(v < rule.speed) or waited >= rule.max_wait_s - 0.11
        moved_before += prev.executed.startswith("trajectory")
    assert moved_before >= 3
    # the recorded end of an execution is the settled one: the next capture follows at once
    at_once = [
        call.capture_time_s == pytest.approx(prev.execution_end_s)
        for prev, call in zip(result.calls, result.calls[1:], strict=False)
        if prev.execution_end_s is not None
    ]
    assert sum(at_once) >= len(at_once) - 1


def test_async_follows_the_whole_plan_while_the_next_call_is_pending(response_world):
    cfg = EpisodeConfig(planning="async", planner_latency="1.0", max_calls=8)
    result = run_episode(
        response_world, make_planner("teacher"), cfg, episode=plain_episode(), video=False
    )
    moves = [c for c in result.calls if (c.executed or "").startswith("trajectory")]
    assert moves
    for c in moves:  # --waypoints-per-call is ignored: every deprojected waypoint is followed
        n = len(c.waypoints_world)
        assert c.executed == f"trajectory: {n} of {n} waypoints"
    poses = result.poses
    moving = 0
    for c in result.calls[1:]:
        at = [
            poses[np.argmin(abs(poses[:, 0] - t)), 1:3] for t in (c.capture_time_s, c.answer_time_s)
        ]
        moving += np.linalg.norm(at[1] - at[0]) > 0.05
    assert moving >= 2  # the robot walked on while calls were pending


def test_async_turn_preempts_the_plan_and_a_late_stop_ends_where_the_robot_is(response_world):
    planner = Scripted(["↓", "←", "↓", "STOP"], stage2=("[0.5,0.6] [0.5,0.4] [0.5,0.2]",))
    cfg = EpisodeConfig(planning="async", planner_latency="0.5", max_calls=6)
    result = run_episode(response_world, planner, cfg, episode=plain_episode(), video=False)
    kinds = [c.executed.split(":")[0].split(" ")[0] for c in result.calls]
    assert kinds == ["trajectory", "turn", "trajectory", "stop"]
    turn = result.calls[1]
    # from the turn's start no forward twist of the old plan is sent until the next plan
    twists = result.twists
    during = (twists[:, 0] >= turn.execution_start_s) & (twists[:, 0] < turn.execution_end_s)
    assert np.allclose(twists[during, 1:3], 0.0)
    assert result.termination == "stop"
    assert result.metrics.sim_time_s == pytest.approx(result.poses[-1, 0])
