"""The fault suite's parts without running episodes: scenarios, conditions, judging, outputs,
and the command line's bad input (exit 2, nothing written)."""

from __future__ import annotations

import json
import math
import os
import threading
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

import traj_vln_mj.faults.suite as suite_module
from traj_vln_mj.control.guard import scene_footprint
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.eval.worker import thread_env
from traj_vln_mj.faults.__main__ import main
from traj_vln_mj.faults.conditions import apply_conditions
from traj_vln_mj.faults.report import format_table, suite_passed, write_outputs
from traj_vln_mj.faults.scenarios import (
    FAULT_EPISODES_PATH,
    Scenario,
    Thresholds,
    believed_mounts,
    scenario_names,
    select,
)
from traj_vln_mj.faults.suite import ScenarioResult, SuiteSettings, judge, run_suite
from traj_vln_mj.planners.teacher import TeacherPlanner
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import load_mounts
from traj_vln_mj.robot.physics_model import OBSTACLE_PREFIX, WithUnmappedBoxes, add_scene_obstacles
from traj_vln_mj.scene.episodes import load_episodes

ISSUE_NAMES = (
    "latency-0.5-sync",
    "latency-1.5-sync",
    "latency-3-sync",
    "latency-1.5-async",
    "deadband-low",
    "deadband-high",
    "latency-split",
    "lapse-1s",
    "blocked",
    "odometry-drift",
    "imu-60ms",
    "mount-error",
    "doorway",
    "sharp-turns",
)


def test_every_named_scenario_exists_and_selection_keeps_suite_order() -> None:
    assert set(ISSUE_NAMES) <= set(scenario_names())
    chosen = select("doorway,nominal")
    assert [s.name for s in chosen] == ["nominal", "doorway"]
    with pytest.raises(UnknownNameError, match="latency-split"):
        select("nominal,latency-9")


def test_simulated_profiles_change_only_the_robot() -> None:
    """deadband-high takes the ranges' high ends; latency-split 0.5 s / 0 s; odometry-drift 3x
    the rates and a bias; nominal leaves the plant's profile alone."""
    base = load_response_profile()
    by = {s.name: s for s in select(None)}
    assert by["nominal"].simulated_profile() is None
    high = by["deadband-high"].simulated_profile()
    assert high is not None and high.command.dead_band_linear == pytest.approx(0.20)
    low = by["deadband-low"].simulated_profile()
    assert low is not None and low.command.dead_band_linear == pytest.approx(0.12)
    split = by["latency-split"].simulated_profile()
    assert split is not None
    assert (split.command.latency_s, split.command.start_hold_s) == (0.5, 0.0)
    drift = by["odometry-drift"].simulated_profile()
    assert drift is not None
    assert drift.odometry.position_rw == pytest.approx(3 * base.odometry.position_rw)
    assert drift.odometry.yaw_bias_per_m == pytest.approx(0.02)
    imu = by["imu-60ms"].simulated_profile()
    assert imu is not None and imu.sensing.imu_latency_s == pytest.approx(0.06)


def test_believed_mount_error_is_3_deg_and_5_cm() -> None:
    true = load_mounts()[G1.HEAD_CAMERA].parent_T_camlink
    off = believed_mounts((3.0, 0.05))[G1.HEAD_CAMERA].parent_T_camlink
    assert np.linalg.norm(off[:3, 3] - true[:3, 3]) == pytest.approx(0.05, abs=1e-3)
    cos = (np.trace(true[:3, :3].T @ off[:3, :3]) - 1) / 2
    assert math.degrees(math.acos(np.clip(cos, -1, 1))) == pytest.approx(3.0, abs=1e-6)


class _BareScene:
    """A 2 m x 2 m floor at 0.1 m cells with no obstacles (an ObstacleScene)."""

    walkable = SimpleNamespace(
        origin=np.zeros(2), resolution=0.1, robot_radius=0.2, floor=None, free=np.ones((20, 20))
    )

    def obstacle_cells(self) -> tuple[np.ndarray, tuple[float, float]]:
        return np.zeros((20, 20), bool), (0.05, 1.4)


def test_an_unmapped_box_is_contact_geometry_the_walkable_grid_does_not_hold() -> None:
    """The cells whose centres lie in the box (edges included) block the guard-off footprint and
    become one physics collision box, while the walkable grid stays the scene's."""
    scene = _BareScene()
    boxed = WithUnmappedBoxes(scene, ((1.0, 0.5, 0.2, 0.1),))
    assert boxed.walkable is scene.walkable
    blocked, band = boxed.obstacle_cells()
    ii, jj = np.nonzero(blocked)
    assert set(jj) == {8, 9, 10, 11, 12} and set(ii) == {4, 5, 6} and band == (0.05, 1.4)
    fp = scene_footprint(boxed)
    # the box cells reach y = 0.65; the 0.2 m disc touches them from y = 0.8, not from 0.9
    assert fp.overlaps(np.array([1.0, 0.8])) and not fp.overlaps(np.array([1.0, 0.9]))
    spec = mujoco.MjSpec()
    assert add_scene_obstacles(spec, boxed) == 1
    model = spec.compile()
    geom = model.geom(f"{OBSTACLE_PREFIX}0")
    # 5 x 3 cells of 0.1 m around (1.0, 0.5), spanning the 0.05-1.4 m band
    np.testing.assert_allclose(geom.pos, [1.0, 0.5, 0.725], atol=1e-9)
    np.testing.assert_allclose(geom.size, [0.25, 0.15, 0.675], atol=1e-9)


def test_fault_episodes_load_in_their_scenes() -> None:
    eps = load_episodes(FAULT_EPISODES_PATH)
    ids = {e.episode_id for e in eps}
    assert {"doorway_0", "doorway_1", "doorway_2", "sharp_0", "sharp_1", "sharp_2"} <= ids
    assert all(len(e.reference_path) > 5 for e in eps)


def _record(sr: float, ne: float, **extra: object) -> dict:
    return {
        "key": "s/e/w1",
        "status": "ok",
        "termination": extra.pop("termination", "stop"),
        "falls": 0,
        "contacts": 0,
        "metrics": {"sr": sr, "ne": ne, "waypoint_error_m": {"mean": 0.01, "max": 0.02}},
        **extra,
    }


def test_judge_applies_the_thresholds(tmp_path: Path) -> None:
    """SR, NE and the turn bound max(2 deg, 5 %) decide; a 90 deg turn may be 4.5 deg off."""
    nominal = select("nominal")[0]
    ok = judge(nominal, [_record(1.0, 0.2)])
    assert ok.passed and ok.sr == 1.0 and ok.ne_m == pytest.approx(0.2)
    far = judge(nominal, [_record(1.0, 0.8)])
    assert not far.passed and "ne_m" in far.misses[0]
    run = tmp_path / "run"
    run.mkdir()
    turns = [
        {"turn": {"commanded_deg": 90.0, "error_deg": 4.0}, "executed": "turn"},
        {"turn": {"commanded_deg": 15.0, "error_deg": 1.9}, "executed": "turn"},
    ]
    (run / "episode.json").write_text(json.dumps({"calls": turns, "contact_times": []}))
    assert judge(nominal, [_record(1.0, 0.1, run_dir=str(run))]).passed
    turns[1]["turn"]["error_deg"] = 2.5
    (run / "episode.json").write_text(json.dumps({"calls": turns, "contact_times": []}))
    bad = judge(nominal, [_record(1.0, 0.1, run_dir=str(run))])
    assert not bad.passed and bad.turn_error_deg_max == pytest.approx(4.0)


def test_blocked_passes_on_stalled_with_contacts_only_at_the_box(tmp_path: Path) -> None:
    blocked = select("blocked")[0]
    run = tmp_path / "run"
    run.mkdir()
    poses = {"columns": ["t", "x", "y", "yaw"], "values": [[0, 0, 0, 0], [1, 2.0, 2.0, 0]]}
    episode = {"calls": [], "contact_times": [1.0], "poses": poses}
    (run / "episode.json").write_text(json.dumps(episode))
    box = [[2.3, 2.0, 0.35, 0.35]]
    rec = _record(0.0, 4.0, termination="stalled", run_dir=str(run), unmapped_boxes=box)
    assert judge(blocked, [rec]).passed
    assert not judge(blocked, [{**rec, "termination": "stop"}]).passed
    far = [[5.0, 5.0, 0.35, 0.35]]
    assert not judge(blocked, [{**rec, "unmapped_boxes": far}]).passed


def test_outputs_follow_the_schema(tmp_path: Path) -> None:
    nominal, doorway = select("nominal,doorway")
    results = [judge(nominal, [_record(1.0, 0.1)]), judge(doorway, [_record(0.0, 3.0)])]
    header = {"controller": {"name": "x"}, "controller_config": None, "plant": "response"}
    paths = write_outputs(results, header, tmp_path)
    data = json.loads(paths["json"].read_text())
    assert data["passed"] is False and not suite_passed(results)
    keys = {"name", "episodes", "sr", "ne_m", "turn_error_deg_max", "waypoint_error_m_mean"}
    assert keys | {"stalls", "falls", "passed", "thresholds"} <= set(data["scenarios"][0])
    assert paths["png"].stat().st_size > 1000 and "| doorway |" in paths["md"].read_text()
    assert "FAIL" in format_table(results)


@pytest.mark.parametrize(
    "argv",
    [
        ["--scenarios", "nope"],
        ["--controller", "no_such_module_xyz:Thing"],
        ["--episodes-per-scenario", "4", "--scenarios", "nominal"],
        ["--workers", "0", "--scenarios", "nominal"],
    ],
)
def test_bad_input_exits_2_with_one_line_and_writes_nothing(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    assert not out.exists()


def test_scenarios_run_side_by_side_and_come_back_in_suite_order(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """With two workers the first scenario finishes only after the second started and finished
    (it waits for it: both ran at once), yet the results keep the suite's order; the worker
    processes' thread pools are shared out while the scenarios run, and restored after."""
    second_done = threading.Event()
    seen_env: list[str | None] = []

    def fake(scenario: Scenario, suite: SuiteSettings) -> ScenarioResult:
        if scenario.name == "nominal":
            assert second_done.wait(timeout=30), "the second scenario never ran beside the first"
        else:
            second_done.set()
        seen_env.append(os.environ.get("OMP_NUM_THREADS"))
        return judge(scenario, [_record(1.0, 0.1)])

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(suite_module, "run_scenario", fake)
    chosen = select("nominal,latency-0.5-sync")
    results = run_suite(chosen, SuiteSettings(out=tmp_path, workers=2))
    assert [r.name for r in results] == ["nominal", "latency-0.5-sync"]
    assert all(r.passed for r in results)
    assert seen_env == [thread_env(2)["OMP_NUM_THREADS"]] * 2
    assert "OMP_NUM_THREADS" not in os.environ


def test_unmapped_boxes_cannot_be_added_to_a_built_world() -> None:
    """The boxes are part of the world's model (build_world compiles them in): a world built
    without them is refused, one built with them passes (a profile of None changes nothing)."""
    box = ((1.0, 0.5, 0.2, 0.1),)
    with pytest.raises(ConfigError, match="build_world"):
        apply_conditions(SimpleNamespace(unmapped_boxes=()), None, box)
    world = SimpleNamespace(unmapped_boxes=box, plant=object())
    apply_conditions(world, None, box)
    assert world.unmapped_boxes == box


def test_the_ne_bound_is_the_teachers_stop_distance() -> None:
    """The teacher says STOP anywhere within its stop distance of the goal, so a tighter NE bound
    would fail a controller for where the planner chose to stop."""
    assert Thresholds().max_ne_m == TeacherPlanner().stop_distance == 0.6
