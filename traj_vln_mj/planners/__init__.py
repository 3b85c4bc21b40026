"""Planners: the protocol, the registry and the built-in kinds (imported lazily)."""

from traj_vln_mj.planners.base import (
    ImageConfig,
    Planner,
    Privileged,
    Stage1Request,
    Stage2Request,
)
from traj_vln_mj.planners.registry import make_planner, planner_kinds, register_planner

__all__ = [
    "ImageConfig",
    "Planner",
    "Privileged",
    "Stage1Request",
    "Stage2Request",
    "make_planner",
    "planner_kinds",
    "register_planner",
]
