"""A planner written from README's description of stage1/stage2 only: its optional members get
their documented defaults; a planner missing a required member is refused before the episode in
one line (exit 2 through ``run``)."""

from __future__ import annotations

import json

import pytest

from traj_vln_mj.episode import EpisodeConfig, run_episode
from traj_vln_mj.planners import ImageConfig
from traj_vln_mj.planners.base import ExecutionMode
from traj_vln_mj.planners.members import (
    OPTIONAL_MEMBERS,
    REQUIRED_MEMBERS,
    PlannerInterfaceError,
    complete_planner,
)
from traj_vln_mj.planners.registry import _REGISTRY, register_planner
from traj_vln_mj.scene import load_scene

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


class Minimal:
    """Only the required members: a look-down answer, then STOP."""

    coord_scale = 1.0

    def __init__(self) -> None:
        self.images = ImageConfig(history_count=2, history_size=(64, 64))
        self.calls = 0

    def stage1(self, request) -> str:
        self.calls += 1
        return "↓" if self.calls == 1 else "STOP"

    def stage2(self, request) -> str:
        return "[0.5,0.8]"


class NoCoordScale:
    images = ImageConfig()

    def stage1(self, request) -> str:
        return "STOP"

    def stage2(self, request) -> str:
        return ""


def test_the_optional_members_get_their_defaults():
    planner = complete_planner(Minimal())
    assert planner.execution is ExecutionMode.TRAJECTORY
    assert planner.name == "Minimal"
    assert planner.reset("walk") is None and planner.close() is None
    planner.extra = 3  # attributes set on the adapter reach the planner itself
    assert planner._inner.extra == 3
    assert set(OPTIONAL_MEMBERS) == {"execution", "reset", "close", "name"}


def test_a_complete_planner_is_returned_as_it_is():
    from traj_vln_mj.planners import make_planner

    teacher = make_planner("teacher")
    assert complete_planner(teacher) is teacher


def test_a_minimal_planner_runs_an_episode(tmp_path):
    scene = load_scene("plain_room")
    result = run_episode(
        scene,
        Minimal(),
        EpisodeConfig(max_calls=4),
        episode=scene.episodes[0],
        out_dir=tmp_path / "run",
        video=False,
    )
    assert result.termination == "stop"
    assert result.calls[0].executed.startswith("trajectory")
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    assert episode["planner"] == "Minimal"


@pytest.mark.parametrize("member", REQUIRED_MEMBERS)
def test_a_missing_required_member_is_refused_naming_it(member, tmp_path):
    attrs = {m: getattr(Minimal, m, None) for m in ("stage1", "stage2", "coord_scale")}
    attrs["images"] = ImageConfig()
    del attrs[member]
    planner = type("Partial", (), attrs)()
    scene = load_scene("plain_room")
    with pytest.raises(PlannerInterfaceError, match=f"has no '{member}'"):
        run_episode(scene, planner, episode=scene.episodes[0], out_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_run_refuses_a_planner_without_coord_scale_in_one_line(tmp_path, capsys):
    from traj_vln_mj.run import main

    register_planner("no-coord-scale", lambda: lambda spec, **_: NoCoordScale())
    try:
        rc = main(["plain_room", "--episode", "plain_0", "--planner", "no-coord-scale"])
    finally:
        _REGISTRY[:] = [e for e in _REGISTRY if e.name != "no-coord-scale"]
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error")]
    assert rc == 2
    assert len(err) == 1 and "no 'coord_scale'" in err[0] and "optional" in err[0], err
