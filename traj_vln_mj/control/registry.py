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

import importlib
from dataclasses import dataclass
from pathlib import Path

from traj_vln_mj.control.controller import Controller
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.errors import ConfigError, UnknownNameError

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


def make_controller(spec: ControllerSpec, *, kinematic: bool) -> Controller:
    """The controller ``spec`` names, built as ``cls(cls.Config(), profile=believed)``.

    ``kinematic``: the plant has neither latency nor coast (the kinematic plant), so no believed
    response profile is handed over (``profile=None``); otherwise the shipped
    ``assets/g1/response.toml``. This minimal version knows the shipped names only and their
    default settings; loading ``module:Class`` and ``--controller-config`` settings come with
    the registry of the controllers issue.
    """
    if spec.name not in _SHIPPED:
        raise UnknownNameError("controller", spec.name, controller_names())
    if spec.config is not None:
        raise ConfigError(
            f"controller settings files ({spec.config}) are not read yet; leave the config out "
            "to run the shipped defaults"
        )
    module_name, _, class_name = _SHIPPED[spec.name].partition(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    profile = None if kinematic else load_response_profile()
    controller: Controller = cls(cls.Config(), profile=profile)
    return controller
