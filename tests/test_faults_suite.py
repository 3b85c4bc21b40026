"""The fault suite end to end (one episode per scenario): the shipped follower passes a handful
of scenarios; each seeded faulty controller (tests/controllers_support.py) fails the scenario
meant to catch it and passes ``nominal``; the shipped controllers finish plain_0."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from traj_vln_mj.faults.__main__ import main

SUPPORT = "tests.controllers_support"


def _suite(tmp_path: Path, controller: str, scenarios: str) -> tuple[int, dict]:
    out = tmp_path / "faults"
    code = main(["--controller", controller, "--scenarios", scenarios, "--out", str(out)])
    return code, json.loads((out / "faults.json").read_text())


def test_the_follower_passes_a_handful_of_scenarios(tmp_path: Path) -> None:
    """Exit 0, every scenario passed, the schema's fields, the three outputs."""
    code, data = _suite(tmp_path, "follower", "nominal,blocked,lapse-1s,sharp-turns")
    assert code == 0 and data["passed"] is True
    assert data["plant"] == "response" and data["controller"]["name"] == "follower"
    assert [s["name"] for s in data["scenarios"]] == [
        "nominal",
        "lapse-1s",
        "blocked",
        "sharp-turns",
    ]
    blocked = data["scenarios"][2]
    assert blocked["stalls"] == 3 and blocked["falls"] == 0
    assert (tmp_path / "faults" / "faults.md").is_file()
    assert (tmp_path / "faults" / "faults.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("controller", "scenario"),
    [
        ("TurnsOpenLoop", "latency-split"),
        ("DeadBandNearWaypoints", "deadband-high"),
        ("FollowsBaseWaypoints", "latency-1.5-async"),
        ("CutsCorners", "doorway"),
    ],
)
def test_a_seeded_fault_fails_its_scenario_and_passes_nominal(
    tmp_path: Path, controller: str, scenario: str
) -> None:
    code, data = _suite(tmp_path, f"{SUPPORT}:{controller}", f"nominal,{scenario}")
    verdict = {s["name"]: s["passed"] for s in data["scenarios"]}
    assert verdict == {"nominal": True, scenario: False}, data["scenarios"]
    assert code == 3 and data["passed"] is False


@pytest.mark.parametrize("controller", ["follower", "pure-pursuit", "mpc"])
@pytest.mark.parametrize("plant", ["kinematic", pytest.param("response", marks=pytest.mark.study)])
def test_the_shipped_controllers_finish_plain_0(
    tmp_path: Path, controller: str, plant: str
) -> None:
    """plain_0 through the episode loop: the planner says STOP within the success radius."""
    if controller == "mpc":
        pytest.importorskip("casadi")
    out = tmp_path / "faults"
    code = main(
        ["--controller", controller, "--plant", plant, "--scenarios", "nominal", "--out", str(out)]
    )
    row = json.loads((out / "faults.json").read_text())["scenarios"][0]
    # finishing is SR 1 (the suite's NE bound is stricter: the follower ends plain_0 0.51 m off
    # on the kinematic plant, so its `nominal` row fails there)
    assert row["episodes"] == 1 and row["sr"] == 1.0 and row["falls"] == 0, row
    assert code in (0, 3)
