"""Planner registry: a planner spec string -> a planner, without if-chains in the callers.

A spec is a registered name (``teacher``, ``pixel-goal``), a URL (``http://HOST:PORT``: a remote
planner server), a checkpoint directory, a policy card (a ``.toml`` path or a card name in
``policies/``). Each registered entry has a ``matches(spec)`` predicate; the first match wins, in
registration order. Heavy backends register a factory that imports them lazily.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.planners.base import Planner
from traj_vln_mj.planners.members import complete_planner

PlannerFactory = Callable[..., Planner]


@dataclass(frozen=True)
class _Entry:
    name: str
    factory: Callable[[], PlannerFactory]
    matches: Callable[[str], bool]
    description: str


_REGISTRY: list[_Entry] = []


def register_planner(
    name: str,
    factory: Callable[[], PlannerFactory],
    *,
    matches: Callable[[str], bool] | None = None,
    description: str = "",
) -> None:
    """Register a planner kind.

    ``factory`` is a zero-argument callable returning the planner constructor (so that importing
    the backend happens only when it is used). The constructor is called as
    ``constructor(spec, **options)``. ``matches`` defaults to ``spec == name``.
    """
    _REGISTRY[:] = [e for e in _REGISTRY if e.name != name]
    _REGISTRY.append(_Entry(name, factory, matches or (lambda s, n=name: s == n), description))


def planner_kinds() -> dict[str, str]:
    """Registered planner kinds and their descriptions."""
    _ensure_builtin()
    return {e.name: e.description for e in _REGISTRY}


def make_planner(spec: str, **options: Any) -> Planner:
    """Build the planner a spec names (see module doc). Unknown specs list the valid kinds."""
    _ensure_builtin()
    for entry in _REGISTRY:
        if entry.matches(spec):
            return complete_planner(entry.factory()(spec, **options))
    raise UnknownNameError(
        "planner",
        spec,
        [f"{e.name} ({e.description})" if e.description else e.name for e in _REGISTRY],
    )


_BUILTIN_LOADED = False


def _ensure_builtin() -> None:
    global _BUILTIN_LOADED
    if not _BUILTIN_LOADED:
        _BUILTIN_LOADED = True
        import traj_vln_mj.planners.builtin  # noqa: F401  (registers the built-in kinds)
