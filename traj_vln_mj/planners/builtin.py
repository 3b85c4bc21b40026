"""The built-in planner kinds, registered lazily (backends are imported only when used)."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path

from traj_vln_mj.planners.registry import PlannerFactory, register_planner
from traj_vln_mj.resources import shipped_dir

POLICIES_DIR = shipped_dir("policies")


def _lazy(module: str, attr: str) -> Callable[[], PlannerFactory]:
    return lambda: getattr(importlib.import_module(module), attr)


def _is_url(spec: str) -> bool:
    return spec.startswith(("http://", "https://"))


def _is_vlm(spec: str) -> bool:
    path = Path(spec)
    if path.suffix == ".toml" or (path.is_dir() and (path / "config.json").is_file()):
        return True
    return (POLICIES_DIR / f"{spec}.toml").is_file()


register_planner(
    "teacher",
    _lazy("traj_vln_mj.planners.teacher", "TeacherPlanner"),
    description="privileged teacher: the paper's supervision from the geodesic path",
)
register_planner(
    "pixel-goal",
    _lazy("traj_vln_mj.planners.teacher", "PixelGoalPlanner"),
    description="teacher that answers only the final point (InternVLA-N1-style baseline)",
)
register_planner(
    "remote",
    _lazy("traj_vln_mj.planners.remote", "RemotePlanner"),
    matches=_is_url,
    description="http://HOST:PORT of a `python -m traj_vln_mj.serve` planner server",
    takes_token=True,
)
register_planner(
    "vlm",
    _lazy("traj_vln_mj.planners.vlm", "VlmPlanner"),
    matches=_is_vlm,
    description="a Qwen3-VL / Qwen2.5-VL checkpoint directory, a policy card .toml, or a card "
    "name in policies/",
)
