"""Fake planners and helpers for the eval tests (importable by spawned worker processes).

The factories are ``functools.partial`` objects of the classes here, so they pickle by reference:
pytest puts ``tests/`` on ``sys.path`` and a ``spawn`` child inherits the parent's ``sys.path``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

#: Result fields that legitimately differ between two runs of the same episode.
VOLATILE = ("wall_s", "worker", "run_dir")
VOLATILE_METRICS = ("wall_time_s",)


class MisbehavingPlanner:
    """The teacher, except on episodes whose instruction contains a trigger substring.

    ``crash_once``: the first time (a marker file in ``marker_dir`` remembers it, across worker
    processes) the worker process exits with ``os._exit(17)``; later attempts behave. ``crash``:
    exits every time. ``fail``: raises a RuntimeError (not a TrajVlnError: the episode loop does not
    catch it, the worker must). ``hang_once``: the first time, sleeps for an hour (a hung planner
    server); later attempts behave.
    """

    name = "misbehaving"

    def __init__(
        self,
        marker_dir: str,
        crash_once: str = "",
        crash: str = "",
        fail: str = "",
        hang_once: str = "",
    ) -> None:
        from traj_vln_mj.planners.teacher import TeacherPlanner

        self._teacher = TeacherPlanner()
        self.images = self._teacher.images
        self.coord_scale = self._teacher.coord_scale
        self.execution = self._teacher.execution
        self.marker_dir = Path(marker_dir)
        self.crash_once, self.crash, self.fail = crash_once, crash, fail
        self.hang_once = hang_once

    def reset(self, instruction: str) -> None:
        """Misbehave on trigger instructions, else reset the teacher."""
        if self.crash_once and self.crash_once in instruction:
            marker = self.marker_dir / "crashed_once"
            if not marker.exists():
                marker.write_text(str(os.getpid()))
                os._exit(17)
        if self.crash and self.crash in instruction:
            with (self.marker_dir / "crash_log").open("a") as f:
                f.write(f"{os.getpid()}\n")
            os._exit(17)
        if self.hang_once and self.hang_once in instruction:
            marker = self.marker_dir / "hung_once"
            if not marker.exists():
                marker.write_text(str(os.getpid()))
                time.sleep(3600)
        if self.fail and self.fail in instruction:
            raise RuntimeError("the fake planner fails on purpose")
        self._teacher.reset(instruction)

    def stage1(self, request: Any) -> str:
        """Teacher's answer."""
        return self._teacher.stage1(request)

    def stage2(self, request: Any) -> str:
        """Teacher's answer."""
        return self._teacher.stage2(request)

    def close(self) -> None:
        """Nothing to release."""


def read_lines(path: Path) -> list[dict[str, Any]]:
    """Every line of a results file, parsed (fails on a corrupt line)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def stable(record: dict[str, Any]) -> dict[str, Any]:
    """A record without the fields that vary between identical runs (timings, worker id)."""
    out = {k: v for k, v in record.items() if k not in VOLATILE}
    if out.get("metrics"):
        out["metrics"] = {k: v for k, v in out["metrics"].items() if k not in VOLATILE_METRICS}
    return out


def write_episode_file(path: Path, episodes: list[dict[str, Any]], up_axis: str = "z") -> Path:
    """Write an episodes JSON (our format with ``up_axis`` z)."""
    path.write_text(json.dumps({"up_axis": up_axis, "episodes": episodes}))
    return path


def episode_dict(
    episode_id: str,
    scene_id: str,
    start: list[float],
    yaw_quat: list[float],
    goal: list[float],
    instruction: str,
) -> dict[str, Any]:
    """One episode in VLN-CE field names."""
    return {
        "episode_id": episode_id,
        "scene_id": scene_id,
        "start_position": start,
        "start_rotation": yaw_quat,
        "goals": [{"position": goal, "radius": 3.0}],
        "instruction": {"instruction_text": instruction},
        "reference_path": [],
        "info": {},
    }
