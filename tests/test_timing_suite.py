"""The committed timing suite (bench/timing_suite.py) on the first two shipped episodes: the
teacher under 1 s planner latency on the response plant, sync and async, and on the physics
plant, meets the issue's targets (SR, falls, every turn within max(2 deg, 5 %), waypoint error)."""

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
    lines = dict(
        line.split(": ", 1) for line in capsys.readouterr().out.splitlines() if ": " in line
    )
    for config in ("response_sync", "response_async", "physics"):
        if f"{config}_skipped" in lines:
            continue
        assert float(lines[f"{config}_episodes"]) == 2
        assert float(lines[f"{config}_targets_met"].split()[0]) == 1.0, lines
