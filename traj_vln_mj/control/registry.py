"""Controllers by name: ``--controller NAME`` or ``--controller module:Class``, with settings.

A controller class (see :class:`~traj_vln_mj.control.controller.Controller`) declares its settings
as a kw-only dataclass in the class attribute ``Config`` and is built as
``cls(config, profile=believed_profile)``. :func:`make_controller` reads the settings from the
``--controller-config`` TOML (unknown keys are refused with the valid ones listed); an optional
``[profile]`` table there names the believed response profile (``path = "..."``), by default the
shipped ``assets/g1/response.toml``. Shipped controllers are registered lazily by import path, so
nothing heavy (CasADi for ``mpc``) is imported until one is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: Shipped controllers: name -> "module:Class" (imported when chosen).
_SHIPPED: dict[str, str] = {
    "follower": "traj_vln_mj.control.follower_controller:FollowerController",
}


@dataclass(frozen=True, kw_only=True)
class ControllerSpec:
    """Which controller runs and with which settings (``--controller``, ``--controller-config``).

    ``name``: a registered name (:func:`controller_names`) or ``module:Class``; ``config``: a TOML
    file with the controller's settings (None: its defaults)."""

    name: str = "follower"
    config: Path | None = None


def controller_names() -> list[str]:
    """The registered controller names."""
    return sorted(_SHIPPED)
