"""``python -m traj_vln_mj.run``: its exit code tells every termination apart (outcomes table)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.outcomes import BAD_INPUT_EXIT, RUN_EXIT_CODES, Termination
from traj_vln_mj.planners import ImageConfig
from traj_vln_mj.planners.registry import register_planner
from traj_vln_mj.run import main

#: name -> (stage-1 answer, exception raised by the second call); stage 1 only, a 1-frame history
_FAKES: dict[str, tuple[str, BaseException | None]] = {
    "fake-turner": ("←", None),
    "fake-garbage": ("go forward please", None),
    "fake-runtime-error": ("←", RuntimeError("CUDA out of memory (fake)")),
    "fake-ctrl-c": ("←", KeyboardInterrupt()),
}


def _fake(name: str) -> ScriptedPlanner:
    answer, raises = _FAKES[name]
    return ScriptedPlanner(
        [answer],
        name=name,
        images=ImageConfig(history_count=1, history_size=(64, 64)),
        raise_at=None if raises is None else ("stage1", 2, raises),
    )


for _name in _FAKES:
    register_planner(_name, lambda n=_name: lambda spec, **_: _fake(n), description="test")


def _run(tmp_path, planner: str, *extra: str, scene="plain_room") -> tuple[int, dict | None]:
    out = tmp_path / planner
    argv = [scene, "walk to the small box", "--planner", planner, "--no-video", "--out", str(out)]
    rc = main([*argv, *extra])
    path = out / "episode.json"
    return rc, json.loads(path.read_text()) if path.is_file() else None


def _error_lines(capsys) -> list[str]:
    """The stderr lines of a bad-input run's error (one expected; no traceback)."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("error:")]


def test_exit_code_table_is_the_documented_one():
    assert {t.value: t.exit_code for t in Termination} == {
        "stop": 0,
        "max_calls": 3,
        "stuck": 4,
        "parse_failure": 5,
        "planner_error": 6,
        "fell": 7,
        "robot_error": 1,
        "stalled": 8,
        "interrupted": 130,
    }
    assert set(RUN_EXIT_CODES) == set(Termination) and BAD_INPUT_EXIT == 2


@pytest.mark.parametrize(
    ("planner", "extra", "termination"),
    [
        ("teacher", ["--episode", "plain_1"], "stop"),
        ("fake-turner", ["--max-calls", "2"], "max_calls"),
        ("fake-turner", ["--max-calls", "30"], "stuck"),
        ("fake-garbage", [], "parse_failure"),
        ("fake-runtime-error", [], "planner_error"),
    ],
)
def test_exit_code_per_termination(tmp_path, planner, extra, termination):
    rc, episode = _run(tmp_path, planner, *extra)
    assert episode is not None and episode["termination"] == termination
    assert rc == Termination(termination).exit_code


def test_planner_exception_is_recorded_with_its_type(tmp_path):
    rc, episode = _run(tmp_path, "fake-runtime-error")
    assert rc == 6
    assert "RuntimeError" in episode["calls"][-1]["error"]
    assert "CUDA out of memory (fake)" in episode["calls"][-1]["error"]


def test_ctrl_c_keeps_the_partial_record_and_exits_130(tmp_path, capsys):
    rc, episode = _run(tmp_path, "fake-ctrl-c")
    assert rc == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted" in err.splitlines()[-1]
    assert episode is not None and episode["termination"] == "interrupted"
    assert len(episode["calls"]) >= 1  # the call before Ctrl-C is kept


def _believed(tmp_path, **change):
    from traj_vln_mj.extrinsics.mount_edit import mounts_toml
    from traj_vln_mj.robot import load_mounts

    text = mounts_toml(load_mounts())
    for old, new in change.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "believed.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({'parent = "torso_link"': 'parent = "torso_lnk"'}, "cameras.head.parent: unknown body"),
        ({"width = 640": "width = 320"}, "cameras.head: the believed image is 320x480 px"),
    ],
)
def test_bad_believed_mounts_are_bad_input_before_the_episode(tmp_path, capsys, change, message):
    path = _believed(tmp_path, **change)
    rc, episode = _run(tmp_path, "teacher", "--believed-mounts", str(path))
    err = _error_lines(capsys)
    assert rc == BAD_INPUT_EXIT and episode is None
    assert len(err) == 1 and message in err[0] and str(path) in err[0], err


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    rc, episode = _run(tmp_path, "teacher", "--episode", "no_such_episode")
    err = _error_lines(capsys)
    assert rc == BAD_INPUT_EXIT and episode is None
    assert len(err) == 1 and "unknown episode 'no_such_episode'" in err[0]


def test_unreachable_goal_is_bad_input(tmp_path, capsys):
    """apartment_1 has three free components: a goal in another one cannot be reached."""
    from traj_vln_mj.scene import load_scene

    scene = load_scene("apartment_1")
    walkable = scene.walkable
    field = walkable.distance_field(scene.default_start[:2])
    unreachable = np.argwhere(walkable.free & ~np.isfinite(field.values))
    goal = walkable.cell_to_world(unreachable[len(unreachable) // 2])
    assert walkable.is_free(goal) and not math.isfinite(field.distance(goal))
    rc, episode = _run(
        tmp_path, "teacher", "--goal", str(goal[0]), str(goal[1]), scene="apartment_1"
    )
    err = _error_lines(capsys)
    assert rc == BAD_INPUT_EXIT and episode is None
    assert len(err) == 1 and "reach" in err[0], err


def test_the_run_folder_follows_the_umask(tmp_path):
    import os

    old = os.umask(0o027)
    try:
        rc, _ = _run(tmp_path, "fake-turner", "--max-calls", "1")
    finally:
        os.umask(old)
    out = tmp_path / "fake-turner"
    assert rc == 3 and out.stat().st_mode & 0o777 == 0o750
    modes = {p.name: p.stat().st_mode & 0o777 for p in out.iterdir()}
    assert modes and {"episode.json", "metrics.json", "map.png"} <= set(modes)
    assert set(modes.values()) == {0o640}, modes
