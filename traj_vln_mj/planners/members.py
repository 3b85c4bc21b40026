"""Which members of :class:`~traj_vln_mj.planners.base.Planner` a planner must have, and the
defaults of the optional ones.

Required (a planner missing one is refused before the episode, in one line, exit 2):
``stage1(request) -> str``, ``stage2(request) -> str``, ``images`` (an
:class:`~traj_vln_mj.planners.base.ImageConfig`) and ``coord_scale`` (the number that stands for
1.0 in its trajectory text).

Optional, with these defaults: ``execution`` = ``trajectory``, ``reset(instruction)`` and
``close()`` do nothing, ``name`` is the class name.

:func:`complete_planner` checks a planner and, when it lacks an optional member, wraps it in a
thin adapter that supplies the default and forwards everything else; a complete planner is
returned as it is. :func:`~traj_vln_mj.planners.registry.make_planner` and
:func:`~traj_vln_mj.episode.run_episode` both apply it.
"""

from __future__ import annotations

from typing import Any

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.planners.base import ExecutionMode, Planner

#: Members every planner must have.
REQUIRED_MEMBERS: tuple[str, ...] = ("stage1", "stage2", "images", "coord_scale")
#: Optional members and what the loop takes for each when a planner lacks it.
OPTIONAL_MEMBERS: dict[str, str] = {
    "execution": "trajectory",
    "reset": "does nothing",
    "close": "does nothing",
    "name": "the class name",
}
_CALLABLE = ("stage1", "stage2", "reset", "close")


class PlannerInterfaceError(ConfigError):
    """A planner object lacks a required member (or has one that is not callable)."""


def check_planner(planner: object) -> None:
    """Raise :class:`PlannerInterfaceError` naming the first missing or unusable member."""
    cls = type(planner).__name__
    for member in REQUIRED_MEMBERS:
        if not hasattr(planner, member):
            raise PlannerInterfaceError(
                f"planner {cls} has no {member!r}; a planner needs "
                f"{', '.join(REQUIRED_MEMBERS)} ({', '.join(OPTIONAL_MEMBERS)} are optional)"
            )
    for member in _CALLABLE:
        if hasattr(planner, member) and not callable(getattr(planner, member)):
            raise PlannerInterfaceError(f"planner {cls}'s {member!r} is not callable")
    if hasattr(planner, "execution"):
        value = planner.execution
        try:
            ExecutionMode(value)
        except ValueError:
            valid = ", ".join(m.value for m in ExecutionMode if m is not ExecutionMode.AUTO)
            raise PlannerInterfaceError(
                f"planner {cls}'s execution {value!r} is not one of {valid}"
            ) from None


class _CompletedPlanner:
    """A planner with the optional members it lacked supplied (see the module doc); every other
    attribute (read or set) is the wrapped planner's."""

    def __init__(self, inner: Any) -> None:
        object.__setattr__(self, "_inner", inner)

    def __getattr__(self, key: str) -> Any:
        inner = object.__getattribute__(self, "_inner")
        if hasattr(inner, key):
            return getattr(inner, key)
        if key == "execution":
            return ExecutionMode.TRAJECTORY
        if key == "name":
            return type(inner).__name__
        if key in ("reset", "close"):
            return _no_op
        raise AttributeError(key)

    def __setattr__(self, key: str, value: Any) -> None:
        setattr(object.__getattribute__(self, "_inner"), key, value)

    def __repr__(self) -> str:
        return f"completed({object.__getattribute__(self, '_inner')!r})"


def _no_op(*_args: Any) -> None:
    return None


def complete_planner(planner: Any) -> Planner:
    """``planner`` checked (:func:`check_planner`) with its optional members' defaults."""
    if isinstance(planner, _CompletedPlanner):
        return planner
    check_planner(planner)
    if all(hasattr(planner, m) for m in OPTIONAL_MEMBERS):
        return planner
    return _CompletedPlanner(planner)


__all__ = [
    "OPTIONAL_MEMBERS",
    "REQUIRED_MEMBERS",
    "PlannerInterfaceError",
    "check_planner",
    "complete_planner",
]
