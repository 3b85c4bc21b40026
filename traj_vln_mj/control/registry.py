"""Controllers by name: ``--controller NAME`` or ``--controller module:Class``, with settings.

A controller class (see :class:`~traj_vln_mj.control.controller.Controller`) declares its settings
as a kw-only dataclass in the class attribute ``Config`` and is built as
``cls(config, profile=believed_profile)``. :func:`make_controller` reads the settings from the
``--controller-config`` TOML (unknown keys are refused with the valid ones listed); an optional
``[profile]`` table there names the believed response profile (``path = "..."``, relative to the
TOML file), by default the shipped ``assets/g1/response.toml``. On the kinematic plant
(``kinematic=True``) the robot has neither latency nor coast, so the controller is given
``profile=None``. Shipped controllers are registered lazily by import path, so nothing heavy
(CasADi for ``mpc``) is imported until one is chosen; a plugin adds its own with
:func:`register_controller`. :func:`resolved` is what run folders and eval's identity record.

TOML example (``--controller pure-pursuit --controller-config pp.toml``)::

    lookahead_time_s = 1.5
    max_vx = 0.4

    [profile]
    path = "my_robot_response.toml"
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from traj_vln_mj.control.controller import Controller
from traj_vln_mj.control.response import (
    DEFAULT_PROFILE_PATH,
    ResponseProfile,
    load_response_profile,
)
from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.toml_config import read_toml

#: Shipped controllers: name -> "module:Class" (imported when chosen).
_SHIPPED: dict[str, str] = {
    "follower": "traj_vln_mj.control.follower_controller:FollowerController",
    "pure-pursuit": "traj_vln_mj.control.pure_pursuit:PurePursuitController",
    "mpc": "traj_vln_mj.control.mpc:MpcController",
}
#: Controllers registered at run time (plugins): name -> "module:Class" or the class itself.
_REGISTERED: dict[str, str | type] = {}
#: The table of a controller config that names the believed profile (not a setting).
PROFILE_TABLE = "profile"


@dataclass(frozen=True, kw_only=True)
class ControllerSpec:
    """Which controller runs and with which settings (``--controller``, ``--controller-config``).

    ``name``: a registered name (:func:`controller_names`) or ``module:Class``; ``config``: a TOML
    file with the controller's settings (None: its defaults)."""

    name: str = "follower"
    config: Path | None = None


class ControllerSettings(typing.NamedTuple):
    """What a spec resolves to: the class, its ``Config`` instance and the believed profile's
    path."""

    cls: type
    config: Any
    profile_path: Path


def controller_names() -> list[str]:
    """The registered controller names (shipped and plugins)."""
    return sorted(set(_SHIPPED) | set(_REGISTERED))


def register_controller(name: str, target: str | type) -> None:
    """Register ``name`` for ``--controller NAME``: ``target`` is ``"module:Class"`` (imported
    when chosen) or the class. Re-registering a name replaces it; shipped names are refused."""
    if name in _SHIPPED:
        raise ConfigError(f"controller name {name!r} is shipped; choose another name")
    if not name or ":" in name:
        raise ConfigError(f"controller name {name!r} must be non-empty and contain no ':'")
    _REGISTERED[name] = target


def class_path(name: str) -> str:
    """``module:Class`` of a registered name or of a ``module:Class`` spec itself."""
    if ":" in name:
        return name
    target = _REGISTERED.get(name, _SHIPPED.get(name))
    if target is None:
        raise UnknownNameError("controller", name, [*controller_names(), "module:Class"])
    if isinstance(target, str):
        return target
    return f"{target.__module__}:{target.__qualname__}"


def load_class(name: str) -> type:
    """The controller class of ``name`` (registered name or ``module:Class``), checked to have a
    dataclass ``Config`` and the :class:`Controller` methods; one-line errors otherwise."""
    target = _REGISTERED.get(name)
    if isinstance(target, type):
        cls = target
    else:
        path = class_path(name)
        module_name, _, attr = path.partition(":")
        if not module_name or not attr:
            raise ConfigError(f"--controller {name!r}: expected NAME or module:Class")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            raise ConfigError(
                f"--controller {name!r}: cannot import module {module_name!r} ({exc}); "
                f"known controllers: {', '.join(controller_names())}"
            ) from None
        found = getattr(module, attr, None)
        if not isinstance(found, type):
            raise ConfigError(
                f"--controller {name!r}: module {module_name!r} has no class {attr!r}"
            )
        cls = found
    config_cls = getattr(cls, "Config", None)
    if config_cls is None or not dataclasses.is_dataclass(config_cls):
        raise ConfigError(
            f"--controller {name!r}: {cls.__qualname__} needs a dataclass class attribute Config"
        )
    missing = [
        m for m in ("reset", "set_plan", "request_turn", "step", "sent") if not hasattr(cls, m)
    ]
    if missing:
        raise ConfigError(
            f"--controller {name!r}: {cls.__qualname__} lacks the Controller method(s) "
            f"{', '.join(missing)} (traj_vln_mj/control/controller.py)"
        )
    return cls


def _setting(config_cls: type, key: str, value: Any, hints: dict[str, Any], source: str) -> Any:
    """``value`` checked against the field's type (bool, int, float, str; others pass)."""
    kind = hints.get(key)
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif kind is str:
        ok = isinstance(value, str)
    else:
        ok = True
    if not ok:
        name = getattr(kind, "__name__", str(kind))
        raise ConfigError(f"{source}: {key} must be a {name}, got {value!r}")
    return value


def read_settings(
    config_cls: type, raw: dict[str, Any], *, source: str, base_dir: Path | None = None
) -> tuple[Any, Path]:
    """``config_cls`` built from a TOML-shaped dict, and the believed profile's path; one-line
    :class:`ConfigError` naming an unknown key (with the valid ones) or a wrong type."""
    hints = typing.get_type_hints(config_cls)
    valid = [f.name for f in dataclasses.fields(config_cls) if f.init]
    kwargs: dict[str, Any] = {}
    profile_path = DEFAULT_PROFILE_PATH
    for key, value in raw.items():
        if key == PROFILE_TABLE:
            profile_path = _profile_path(value, source, base_dir)
        elif key in valid:
            kwargs[key] = _setting(config_cls, key, value, hints, source)
        else:
            listed = ", ".join([*valid, f"[{PROFILE_TABLE}]"])
            raise ConfigError(f"{source}: unknown setting {key!r}; valid: {listed}")
    try:
        return config_cls(**kwargs), profile_path
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{source}: {str(exc).splitlines()[0]}") from None


def _profile_path(value: Any, source: str, base_dir: Path | None) -> Path:
    if not isinstance(value, dict) or set(value) - {"path"} or "path" not in value:
        raise ConfigError(f'{source}: [{PROFILE_TABLE}] must hold exactly path = "FILE.toml"')
    path = Path(str(value["path"])).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if not path.is_file():
        raise ConfigError(f"{source}: [{PROFILE_TABLE}] path {str(path)!r} is not a file")
    return path


def load_settings(spec: ControllerSpec) -> ControllerSettings:
    """The class, its settings (``spec.config`` or the defaults) and the believed profile path."""
    cls = load_class(spec.name)
    raw: dict[str, Any] = {}
    base_dir = None
    if spec.config is not None:
        path = Path(spec.config)
        raw = read_toml(path, what="--controller-config")
        base_dir = path.parent
    source = f"controller {spec.name!r} config" + (f" {str(spec.config)!r}" if spec.config else "")
    config_cls: type = cls.Config  # type: ignore[attr-defined]  # checked by load_class
    config, profile_path = read_settings(config_cls, raw, source=source, base_dir=base_dir)
    return ControllerSettings(cls, config, profile_path)


def make_controller(spec: ControllerSpec, *, kinematic: bool) -> Controller:
    """Build the controller ``spec`` names with its settings; on the kinematic plant
    (``kinematic``) without a believed profile (that robot has no latency, dead band or coast)."""
    settings = load_settings(spec)
    profile: ResponseProfile | None = None
    if not kinematic:
        profile = load_response_profile(settings.profile_path)
    controller = settings.cls(settings.config, profile=profile)
    if not isinstance(controller, Controller):
        raise ConfigError(f"--controller {spec.name!r}: the built object is not a Controller")
    return controller


def _plain(value: Any) -> Any:
    """A JSON-friendly copy of a setting value."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {k: _plain(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def resolved(spec: ControllerSpec) -> dict[str, Any]:
    """What a run folder and eval's identity record of the controller: its name, class path,
    every setting (defaults included) and the believed profile's path."""
    settings = load_settings(spec)
    return {
        "name": spec.name,
        "class": class_path(spec.name),
        "settings": {
            f.name: _plain(getattr(settings.config, f.name))
            for f in dataclasses.fields(settings.config)
        },
        "profile": str(settings.profile_path),
        "profile_sha256": hashlib.sha256(settings.profile_path.read_bytes()).hexdigest()[:16],
    }


def describe(controller: Controller, spec: ControllerSpec) -> dict[str, Any]:
    """What a run folder records of the controller that really ran: the ``--controller`` name,
    its class, every setting of its ``config`` (defaults and the loop's own values included: the
    shipped follower takes deploy's caps) and the believed profile it was built with."""
    config = getattr(controller, "config", None)
    settings = (
        {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}
        if config is not None and dataclasses.is_dataclass(config)
        else {}
    )
    cls = type(controller)
    out: dict[str, Any] = {
        "name": spec.name,
        "class": f"{cls.__module__}:{cls.__qualname__}",
        "settings": settings,
        "config_file": None if spec.config is None else str(spec.config),
    }
    if spec.config is not None:
        out["config_sha256"] = hashlib.sha256(Path(spec.config).read_bytes()).hexdigest()[:16]
    return out
