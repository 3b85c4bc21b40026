"""Planner latency in simulated time: the forms of --planner-latency, per-attempt draws, the
plant stepping (commands lapsing) while a call is pending, and replaying a recorded trace."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.timing_support import Scripted, plain_episode, plain_world
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import FreeFloorBase, ResponsePlant
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.errors import ConfigError, EpisodeError
from traj_vln_mj.planner_latency import (
    LatencyKind,
    LatencyTraceError,
    parse_planner_latency,
)

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


@pytest.fixture(scope="module")
def world():
    w = plain_world("response")
    yield w
    w.close()


def test_every_form_parses_and_bad_ones_say_what_is_valid(tmp_path):
    assert parse_planner_latency("0").is_zero
    assert parse_planner_latency(1.5).seconds == 1.5
    lat = parse_planner_latency("lognormal:0.8:0.4")
    assert (lat.kind, lat.median_s, lat.sigma) == (LatencyKind.LOGNORMAL, 0.8, 0.4)
    assert parse_planner_latency("measured").kind is LatencyKind.MEASURED
    for bad, words in (
        ("-1", ">= 0"),
        ("fast", "not a number"),
        ("lognormal:1", "lognormal:MEDIAN:SIGMA"),
        ("lognormal:x:1", "MEDIAN"),
        (f"trace:{tmp_path}", "does not exist"),
    ):
        with pytest.raises(ConfigError, match=words) as info:
            parse_planner_latency(bad)
        assert "\n" not in str(info.value)
    with pytest.raises(EpisodeError, match="planning"):
        EpisodeConfig(planning="sometimes")


def test_lognormal_draws_are_seeded_per_call_stage_and_attempt_with_the_given_median():
    lat = parse_planner_latency("lognormal:1.2:0.5")

    def draw(seed=3, call=0, stage=1, attempt=1):
        return lat.seconds_for(seed=seed, call=call, stage=stage, attempt=attempt, wall_s=0.0)

    assert draw() == draw()
    assert len({draw(), draw(call=1), draw(stage=2), draw(attempt=2), draw(seed=4)}) == 5
    many = np.array([draw(call=i) for i in range(4000)])
    assert np.median(many) == pytest.approx(1.2, rel=0.05)
    assert np.std(np.log(many)) == pytest.approx(0.5, rel=0.05)


def test_the_response_plant_runs_out_the_last_command_then_stands_while_coasting():
    plant = ResponsePlant(FreeFloorBase())
    plant.reset(np.zeros(3))
    for _ in range(15):  # walking at 0.4 m/s
        plant.apply(Twist(0.4, 0.0, 0.0), 0.1)
    x0 = plant.true_pose2d()[0]
    plant.coast(0.1)
    assert plant.velocity[0] > 0.25  # the command is still valid (0.25 s) and late (0.15 s)
    for _ in range(20):
        plant.coast(0.1)
    assert abs(plant.velocity[0]) < 1e-3  # it lapsed: the robot stands
    assert plant.true_pose2d()[0] - x0 > 0.1  # and coasted meanwhile


def test_each_attempt_pays_its_latency_and_a_turn_pays_stage_one_only(world):
    # call 0: a malformed answer, retried (2 stage-1 attempts); call 1: a turn; call 2: a move
    planner = Scripted(["??", "←", "↓", "STOP"])
    cfg = EpisodeConfig(planner_latency="0.7", max_calls=5)
    result = run_episode(world, planner, cfg, episode=plain_episode(), video=False)
    calls = result.calls
    assert [(e["stage"], e["attempt"]) for e in calls[0].latency] == [(1, 1), (1, 2)]
    assert [(e["stage"], e["attempt"]) for e in calls[1].latency] == [(1, 1), (2, 1)]
    assert [e["stage"] for e in calls[2].latency] == [1]
    for call in calls:
        assert all(e["latency_s"] == 0.7 for e in call.latency)
    # the answer arrives the latencies after the capture; the down frame after stage 1's
    c = calls[1]
    assert c.down_capture_time_s == pytest.approx(c.capture_time_s + 0.7, abs=1e-6)
    assert c.answer_time_s == pytest.approx(c.capture_time_s + 1.4, abs=1e-6)
    assert c.execution_start_s == pytest.approx(c.answer_time_s, abs=1e-6)
    # nothing is sent while a sync call is pending: no twist between capture and answer
    twist_times = result.twists[:, 0]
    pending = (twist_times > c.capture_time_s + 1e-9) & (twist_times < c.answer_time_s - 1e-9)
    assert not pending.any()
    # the simulation advanced by every latency
    total = sum(e["latency_s"] for call in calls for e in call.latency)
    assert result.metrics.sim_time_s >= total


def test_latency_zero_keeps_calls_instant(world):
    result = run_episode(
        world, Scripted(["↓", "STOP"]), EpisodeConfig(max_calls=3), episode=plain_episode()
    )
    for call in result.calls:
        assert call.answer_time_s == pytest.approx(call.capture_time_s)


def test_measured_latency_is_the_wall_time_and_a_trace_replays_it(world, tmp_path):
    ep = plain_episode("plain_1")
    first = run_episode(
        world,
        Scripted(["↓", "↓", "→", "↓", "STOP"]),
        EpisodeConfig(planner_latency="measured", max_calls=6),
        episode=ep,
        out_dir=tmp_path / "a",
        video=False,
    )
    for call in first.calls:
        for e in call.latency:
            assert e["latency_s"] == e["wall_s"]
    again = run_episode(
        world,
        Scripted(["↓", "↓", "→", "↓", "STOP"]),
        EpisodeConfig(planner_latency=f"trace:{tmp_path / 'a'}", max_calls=6),
        episode=ep,
        video=False,
    )
    latencies = [[e["latency_s"] for e in c.latency] for c in first.calls]
    assert [[e["latency_s"] for e in c.latency] for c in again.calls] == latencies
    assert np.allclose(again.poses[-1], first.poses[-1])


def test_a_run_past_the_end_of_its_trace_is_refused_with_exit_2(world, tmp_path):
    from traj_vln_mj.run import main

    run_episode(
        world,
        Scripted(["↓", "STOP"]),
        EpisodeConfig(planner_latency="0.5", max_calls=3),
        episode=plain_episode(),
        out_dir=tmp_path / "short",
        video=False,
    )
    trace = json.loads((tmp_path / "short" / "episode.json").read_text())
    assert len(trace["calls"]) == 2
    with pytest.raises(LatencyTraceError, match="no entry for call 1 stage 2"):
        run_episode(
            world,
            Scripted(["↓"]),  # never stops: goes past the trace's two calls
            EpisodeConfig(planner_latency=f"trace:{tmp_path / 'short'}", max_calls=4),
            episode=plain_episode(),
            video=False,
        )
    out = tmp_path / "refused"
    code = main(
        [
            "plain_room",
            "--episode",
            "plain_3",
            "--planner-latency",
            f"trace:{tmp_path / 'short' / 'episode.json'}",
            "--no-video",
            "--out",
            str(out),
        ]
    )
    assert code == 2
    assert not out.exists()


def test_simulated_latency_is_refused_on_a_robot():
    from traj_vln_mj.episode import EpisodeIO, GoalSpec, _Loop

    class Robot:  # a Plant that knows no truth
        kind = "sdk"
        collisions = 0
        time = 0.0

        def reset(self, pose):
            pass

        def apply(self, twist, dt):
            pass

        def odometry(self):
            return np.zeros(3)

        def body_state(self):
            pass

    io = EpisodeIO(plant=Robot(), frames=None, cameras=None, mounts={})
    with pytest.raises(EpisodeError, match="simulated time"):
        spec = GoalSpec(None, [], "go", [])
        _Loop(io, Scripted(["STOP"]), EpisodeConfig(planner_latency="1"), spec, None, None, None)
    assert math.isfinite(EpisodeConfig(planner_latency="2").latency.seconds)
