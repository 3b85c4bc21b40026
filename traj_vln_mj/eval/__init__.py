"""Batch evaluation: many episodes and scenes, resumable, local worker processes or Ray.

``python -m traj_vln_mj.eval EPISODES... --planner P --workers N --out DIR`` (see
``docs/eval.md``). Modules: :mod:`~traj_vln_mj.eval.jobs` (episode list, stable keys and seeds),
:mod:`~traj_vln_mj.eval.results` (atomic JSONL), :mod:`~traj_vln_mj.eval.worker` (one worker's
planner and world), :mod:`~traj_vln_mj.eval.runner` (local pool, scheduler, resume),
:mod:`~traj_vln_mj.eval.ray_backend` (Ray actors, optional), :mod:`~traj_vln_mj.eval.summary`
(means and 95% intervals), :mod:`~traj_vln_mj.eval.sweep` (SR/OS vs waypoints per call plot).
Nothing heavy is imported here.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "Job",
    "ResultsFile",
    "WorkerSettings",
    "build_jobs",
    "evaluate",
    "read_results",
    "summarise",
]

_EXPORTS = {
    "Job": "traj_vln_mj.eval.jobs",
    "build_jobs": "traj_vln_mj.eval.jobs",
    "ResultsFile": "traj_vln_mj.eval.results",
    "read_results": "traj_vln_mj.eval.results",
    "WorkerSettings": "traj_vln_mj.eval.worker",
    "evaluate": "traj_vln_mj.eval.runner",
    "summarise": "traj_vln_mj.eval.summary",
}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'traj_vln_mj.eval' has no attribute {name!r}")
