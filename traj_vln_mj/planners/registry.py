"""Planner registry: a planner spec string -> a planner, without if-chains in the callers.

A spec is a registered name (``teacher``, ``pixel-goal``), a URL (``http://HOST:PORT``: a remote
planner server), a checkpoint directory, a policy card (a ``.toml`` path or a card name in
``policies/``). Each registered entry has a ``matches(spec)`` predicate; the first match wins, in
registration order. Heavy backends register a factory that imports them lazily.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.planners.base import Planner
from traj_vln_mj.planners.members import complete_planner

PlannerFactory = Callable[..., Planner]


@dataclass(frozen=True)
class _Entry:
    name: str
    factory: Callable[[], PlannerFactory]
    matches: Callable[[str], bool]
    description: str
    takes_token: bool = False


_REGISTRY: list[_Entry] = []


def register_planner(
    name: str,
    factory: Callable[[], PlannerFactory],
    *,
    matches: Callable[[str], bool] | None = None,
    description: str = "",
    takes_token: bool = False,
) -> None:
    """Register a planner kind.

    ``factory`` is a zero-argument callable returning the planner constructor (so that importing
    the backend happens only when it is used). The constructor is called as
    ``constructor(spec, **options)``. ``matches`` defaults to ``spec == name``. ``takes_token``:
    the constructor takes a ``token_file`` option (a planner server's client).
    """
    _REGISTRY[:] = [e for e in _REGISTRY if e.name != name]

    def same_name(spec: str, n: str = name) -> bool:
        return spec == n

    match = matches or same_name
    _REGISTRY.append(_Entry(name, factory, match, description, takes_token))


def planner_kinds() -> dict[str, str]:
    """Registered planner kinds and their descriptions."""
    _ensure_builtin()
    return {e.name: e.description for e in _REGISTRY}


def make_planner(spec: str, *, token_file: str | Path | None = None, **options: Any) -> Planner:
    """Build the planner a spec names (see module doc). Unknown specs list the valid kinds.

    ``token_file`` (the entry points' ``--planner-token-file``): the file holding the bearer token
    of a planner server (``http://HOST:PORT``); given with any other spec it is an error.
    """
    _ensure_builtin()
    for entry in _REGISTRY:
        if entry.matches(spec):
            if token_file is not None:
                if not entry.takes_token:
                    raise ConfigError(
                        f"--planner-token-file is for a planner server (--planner "
                        f"http://HOST:PORT); planner {spec!r} ({entry.name}) takes no token"
                    )
                options["token_file"] = token_file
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
