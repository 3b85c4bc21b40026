"""Every outcome is recorded, never a crash: planner exceptions of any type, unreachable goals and
points, Ctrl-C, answers that are not text; terminations are the one enumeration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.errors import UnreachableGoalError
from traj_vln_mj.outcomes import RUN_EXIT_CODES, Termination
from traj_vln_mj.planners.base import ExecutionMode
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


@pytest.fixture(scope="module")
def world():
    w = build_world(load_scene("apartment_1"))
    yield w
    w.close()


def _other_component_point(walkable, start_xy) -> np.ndarray:
    """A free point of the walkable grid that cannot be reached from ``start_xy``."""
    cells = np.argwhere(walkable.free)
    for ij in cells[:: max(1, len(cells) // 4000)]:
        p = walkable.cell_to_world(ij)
        if walkable.is_free(p) and not walkable.reachable(start_xy, p):
            return p
    raise AssertionError("the scene has a single free component")


@pytest.mark.parametrize(
    "exc",
    [
        RuntimeError("CUDA error: device-side assert"),
        MemoryError("CUDA out of memory"),
        KeyError(3),
    ],
)
def test_any_planner_exception_ends_as_planner_error(world, exc):
    planner = ScriptedPlanner(["↓"], raise_at=("stage2", 2, exc))
    result = run_episode(world, planner, EpisodeConfig(), instruction="walk to the sofa")
    assert result.termination is Termination.PLANNER_ERROR
    assert len(result.calls) == 2
    last = result.calls[-1]
    assert last.error_type == type(exc).__name__
    assert last.error.startswith(type(exc).__name__ + ":")


def test_a_planner_failing_in_reset_is_recorded(world):
    class Failing(ScriptedPlanner):
        def reset(self, instruction):
            raise RuntimeError("weights missing")

    result = run_episode(world, Failing(["STOP"]), EpisodeConfig(), instruction="the sofa")
    assert result.termination is Termination.PLANNER_ERROR
    assert result.calls[-1].error == "RuntimeError: weights missing"


def test_an_answer_that_is_not_text_is_a_parse_failure(world):
    result = run_episode(
        world, ScriptedPlanner([None]), EpisodeConfig(max_parse_retries=1), instruction="the sofa"
    )
    assert result.termination is Termination.PARSE_FAILURE
    assert "not text" in result.calls[-1].error


def test_a_goal_in_another_free_component_is_one_line_unreachable(world):
    start = np.asarray(world.scene.default_start, dtype=np.float64)
    goal = _other_component_point(world.scene.walkable, start[:2])
    with pytest.raises(UnreachableGoalError, match="unreachable from the start") as info:
        run_episode(world, ScriptedPlanner(["STOP"]), instruction="go there", goal=tuple(goal[:2]))
    assert "\n" not in str(info.value)


def test_the_run_cli_refuses_an_unreachable_goal_with_exit_2(world, tmp_path, capsys):
    from traj_vln_mj.run import main

    start = np.asarray(world.scene.default_start, dtype=np.float64)
    goal = _other_component_point(world.scene.walkable, start[:2])
    out = tmp_path / "run"
    rc = main(["apartment_1", "go there", "--goal", f"{goal[0]}", f"{goal[1]}", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("error: goal") and "unreachable" in err[-1]
    assert not out.exists()


def test_an_unreachable_pixel_goal_executes_nothing_and_goes_on(world, monkeypatch):
    walkable = world.scene.walkable
    start = np.asarray(world.scene.default_start, dtype=np.float64)
    # every point the planner draws lies in another free component (the goal check passes)
    monkeypatch.setattr("traj_vln_mj.episode.check_reachable", lambda *a, **k: None)
    monkeypatch.setattr(type(walkable), "reachable", lambda self, a, b: False)
    planner = ScriptedPlanner(["↓", "↓", "STOP"])
    planner.execution = ExecutionMode.PIXEL_GOAL
    result = run_episode(
        world, planner, EpisodeConfig(), instruction="walk to the sofa", start=tuple(start)
    )
    assert result.termination is Termination.STOP
    executed = [c.executed for c in result.calls[:2]]
    assert executed == ["nothing executed: unreachable"] * 2
    np.testing.assert_allclose(result.poses[-1, 1:3], start[:2])


def test_ctrl_c_keeps_the_partial_record_as_interrupted(world, tmp_path):
    planner = ScriptedPlanner(["←", "→"], raise_at=("stage1", 3, KeyboardInterrupt()))
    out = tmp_path / "run"
    result = run_episode(
        world, planner, EpisodeConfig(), instruction="the sofa", out_dir=out, video=False
    )
    assert result.termination is Termination.INTERRUPTED
    assert RUN_EXIT_CODES[result.termination] == 130
    episode = json.loads((out / "episode.json").read_text())
    assert episode["termination"] == "interrupted"
    assert len(episode["calls"]) == 3
    assert episode["calls"][-1]["error_type"] == "KeyboardInterrupt"
    assert (out / "metrics.json").exists()
