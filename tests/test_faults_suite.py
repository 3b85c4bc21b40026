"""The fault suite end to end (one episode per scenario): the shipped follower passes every
scenario on the response plant (what a team's CI runs); ``blocked`` ends stalled against the
unmapped box on the physics plant; each seeded faulty controller (tests/controllers_support.py)
fails the scenario meant to catch it and passes ``nominal``; the shipped controllers finish
plain_0 on the kinematic, response and physics plants."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from traj_vln_mj.control.locomotion import LocomotionPolicyError, require_policy
from traj_vln_mj.faults.__main__ import main
from traj_vln_mj.faults.scenarios import scenario_names

SUPPORT = "tests.controllers_support"


def _suite(tmp_path: Path, controller: str, scenarios: str, *extra: str) -> tuple[int, dict]:
    out = tmp_path / "faults"
    argv = ["--controller", controller, "--scenarios", scenarios, "--out", str(out), *extra]
    code = main(argv)
    return code, json.loads((out / "faults.json").read_text())


@pytest.fixture(scope="module")
def physics_policy() -> None:
    """Skip where the physics plant's policy is not installed."""
    try:
        require_policy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))


def test_the_follower_passes_every_scenario(tmp_path: Path) -> None:
    """The whole suite as CI runs it (one episode per scenario, two at once): exit 0, every
    scenario passed, the schema's fields, the three outputs."""
    code, data = _suite(
        tmp_path,
        "follower",
        ",".join(scenario_names()),
        "--episodes-per-scenario",
        "1",
        "--workers",
        "2",
    )
    rows = data["scenarios"]
    assert [s["name"] for s in rows] == scenario_names()
    assert code == 0 and data["passed"] is True, [(s["name"], s["misses"]) for s in rows]
    assert all(s["passed"] is True and s["episodes"] == 1 for s in rows)
    assert data["plant"] == "response" and data["controller"]["name"] == "follower"
    blocked = rows[scenario_names().index("blocked")]
    assert blocked["stalls"] == 3 and blocked["falls"] == 0 and blocked["sr"] == 0.0
    assert (tmp_path / "faults" / "faults.md").is_file()
    assert (tmp_path / "faults" / "faults.png").stat().st_size > 1000


def test_blocked_on_the_physics_plant_ends_stalled_against_the_box(
    tmp_path: Path, physics_policy: None
) -> None:
    """The unmapped box is collision geometry in the physics world the walkable grid does not
    know: the walking G1 pushes it (guard off) until the stall detector stops it three times,
    without falling and touching nothing else."""
    code, data = _suite(tmp_path, "follower", "blocked", "--plant", "physics")
    row = data["scenarios"][0]
    assert code == 0 and row["passed"] is True, row
    assert row["stalls"] == 3 and row["falls"] == 0 and row["sr"] == 0.0
    (results,) = (tmp_path / "faults").glob("scenarios/blocked/*/results.jsonl")
    (record,) = [json.loads(line) for line in results.read_text().splitlines()]
    assert record["termination"] == "stalled" and record["contacts"] >= 1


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
@pytest.mark.parametrize("plant", ["kinematic", "response", "physics"])
def test_the_shipped_controllers_finish_plain_0(
    tmp_path: Path, controller: str, plant: str, request: pytest.FixtureRequest
) -> None:
    """plain_0 through the episode loop: the planner says STOP within the success radius."""
    if controller == "mpc":
        pytest.importorskip("casadi")
    if plant == "physics":
        request.getfixturevalue("physics_policy")
    code, data = _suite(tmp_path, controller, "nominal", "--plant", plant)
    row = data["scenarios"][0]
    # finishing is SR 1 (the suite's NE bound is stricter: the follower ends plain_0 0.51 m off
    # on the kinematic plant, so its `nominal` row fails there)
    assert row["episodes"] == 1 and row["sr"] == 1.0 and row["falls"] == 0, row
    assert code in (0, 3)
