"""The committed timing suite (bench/timing_suite.py) on the first two shipped episodes: the
teacher under 1 s planner latency on the response plant, sync and async, meets the issue's
targets (SR, every turn within max(2 deg, 5 %), waypoint error), and so does the physics plant
(SR, 0 falls, waypoint error, every turn within the tolerance: the follower sizes its turn
corrections by the gain the last one showed; README, time in the loop)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")

SUITE = Path(__file__).resolve().parents[1] / "bench" / "timing_suite.py"


def test_the_timing_suite_meets_its_targets_on_two_episodes(capsys):
    spec = importlib.util.spec_from_file_location("timing_suite", SUITE)
    suite = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(suite)
    assert suite.main(["--episodes", "2"]) == 0
    lines = {
        key: float(value.split()[0])
        for key, value in (
            line.split(": ", 1) for line in capsys.readouterr().out.splitlines() if ": " in line
        )
    }
    for config in ("response_sync", "response_async"):
        assert lines[f"{config}_episodes"] == 2
        assert lines[f"{config}_targets_met"] == 1.0, lines
    if "physics_skipped" not in lines:
        assert lines["physics_episodes"] == 2
        assert lines["physics_sr"] >= 0.8
        assert lines["physics_falls"] == 0
        assert lines["physics_waypoint_error_m_mean"] <= 0.03
        assert lines["physics_turns_within_tolerance"] == 1.0, lines
