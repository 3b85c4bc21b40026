"""``scene.toml``: the scene folder format, as frozen dataclasses, and its loader.

A scene folder holds ``scene.toml`` and optionally ``episodes.json``. The config names EITHER a
mesh file (``[mesh]``) OR a procedural layout (``[procedural]``); see ``docs/scenes.md``. Angles in
the file are degrees (``*_deg``), lengths metres, world frame z up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.scene.errors import SceneFileNotFoundError
from traj_vln_mj.scene.mesh_import import ImportOptions
from traj_vln_mj.scene.objects import Room, SemanticObject
from traj_vln_mj.scene.procedural import ApartmentSpec, DoorwaySpec, FurnitureSpec, RoomSpec
from traj_vln_mj.scene.up_axis import UP_AXES, UP_AXIS_CHOICES
from traj_vln_mj.scene.walkable import WalkableParams
from traj_vln_mj.toml_config import read_toml

TOP_LEVEL_KEYS = (
    "name",
    "description",
    "mesh",
    "procedural",
    "objects",
    "walkable",
    "start",
    "episodes",
    "episode_specs",
)


@dataclass(frozen=True)
class MeshSource:
    """An external mesh file (path relative to the scene folder) and its placement."""

    path: Path
    options: ImportOptions = ImportOptions()


@dataclass(frozen=True)
class SceneConfig:
    """Everything ``scene.toml`` says. Exactly one of ``mesh`` / ``procedural`` is set."""

    name: str
    folder: Path
    mesh: MeshSource | None = None
    procedural: ApartmentSpec | None = None
    objects: tuple[SemanticObject, ...] = ()
    rooms: tuple[Room, ...] = ()
    walkable: WalkableParams = WalkableParams()
    start: tuple[float, float, float] | None = None
    episodes: Path | None = None
    description: str = ""
    episode_specs: tuple[dict, ...] = field(default=(), repr=False)


def _get(d: dict, key: str, kind: type | tuple, where: str, default: Any = ...) -> Any:
    if key not in d:
        if default is ...:
            raise ConfigError(f"{where}: missing required field {key!r}")
        return default
    v = d[key]
    if not isinstance(v, kind):
        raise ConfigError(f"{where}: field {key!r} must be {kind}, got {type(v).__name__}")
    return v


def _vec(v: Any, n: int, where: str) -> tuple[float, ...]:
    if not (isinstance(v, list) and len(v) == n and all(isinstance(x, int | float) for x in v)):
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(float(x) for x in v)


def _rgb(v: Any, where: str) -> tuple[int, int, int]:
    """An sRGB colour [r, g, b], integers 0-255."""
    rgb = _vec(v, 3, where)
    if not all(0 <= c <= 255 and c == int(c) for c in rgb):
        raise ConfigError(f"{where}: expected sRGB [r, g, b] integers 0-255, got {v!r}")
    return tuple(int(c) for c in rgb)


def _procedural(d: dict, where: str) -> ApartmentSpec:
    rooms = []
    for k, r in enumerate(_get(d, "rooms", list, where)):
        w = f"{where} rooms[{k}]"
        rooms.append(
            RoomSpec(
                name=_get(r, "name", str, w),
                min_xy=_vec(_get(r, "min", list, w), 2, w + ".min"),
                max_xy=_vec(_get(r, "max", list, w), 2, w + ".max"),
                floor=_get(r, "floor", str, w, "wood"),
                floor_color=tuple(int(c) for c in _get(r, "floor_color", list, w, [150, 105, 65])),
                wall=_get(r, "wall", str, w, "wallpaper"),
                wall_color=tuple(int(c) for c in _get(r, "wall_color", list, w, [220, 210, 185])),
            )
        )
    doors = [
        DoorwaySpec(
            at=_vec(_get(x, "at", list, f"{where} doorways[{k}]"), 2, where),
            width=float(_get(x, "width", int | float, where, 1.1)),
        )
        for k, x in enumerate(_get(d, "doorways", list, where, []))
    ]
    furniture = []
    for k, f in enumerate(_get(d, "furniture", list, where, [])):
        w = f"{where} furniture[{k}]"
        size = f.get("size")
        color = f.get("color")
        furniture.append(
            FurnitureSpec(
                kind=_get(f, "kind", str, w),
                at=_vec(_get(f, "at", list, w), 2, w + ".at"),
                yaw=math.radians(float(_get(f, "yaw_deg", int | float, w, 0.0))),
                label=_get(f, "label", str, w, None),
                size=_vec(size, 3, w + ".size") if size is not None else None,
                color=tuple(int(c) for c in color) if color is not None else None,
            )
        )
    return ApartmentSpec(
        rooms=tuple(rooms),
        doorways=tuple(doors),
        furniture=tuple(furniture),
        wall_height=float(_get(d, "wall_height", int | float, where, 2.6)),
        wall_thickness=float(_get(d, "wall_thickness", int | float, where, 0.1)),
        seed=int(_get(d, "seed", int, where, 0)),
    )


def _mesh(d: dict, folder: Path, where: str) -> MeshSource:
    up = _get(d, "up_axis", str, where, "auto")
    if up not in UP_AXIS_CHOICES:
        valid = ", ".join((*UP_AXES, "auto"))
        raise ConfigError(f"{where}: up_axis {up!r} invalid; valid: {valid}")
    path = Path(_get(d, "path", str, where))
    return MeshSource(
        path=path if path.is_absolute() else folder / path,
        options=ImportOptions(
            up_axis=up,
            scale=float(_get(d, "scale", int | float, where, 1.0)),
            origin=_vec(_get(d, "origin", list, where, [0, 0, 0]), 3, where + ".origin"),
            floor_to_zero=bool(_get(d, "floor_to_zero", bool, where, True)),
        ),
    )


def parse_config(data: dict, folder: Path, source: str = "scene.toml") -> SceneConfig:
    """Build a :class:`SceneConfig` from parsed TOML ``data`` (paths relative to ``folder``)."""
    unknown = sorted(set(data) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown keys {unknown}; valid: {', '.join(TOP_LEVEL_KEYS)}")
    has_mesh, has_proc = "mesh" in data, "procedural" in data
    if has_mesh == has_proc:
        raise ConfigError(f"{source}: give exactly one of [mesh] (a scan file) or [procedural]")
    mesh = _mesh(data["mesh"], folder, f"{source} [mesh]") if has_mesh else None
    proc = _procedural(data["procedural"], f"{source} [procedural]") if has_proc else None
    objects = []
    for k, o in enumerate(data.get("objects", [])):
        w = f"{source} objects[{k}]"
        objects.append(
            SemanticObject(
                label=_get(o, "label", str, w),
                position=_vec(_get(o, "position", list, w), 3, w),
                extent=_vec(_get(o, "extent", list, w, [0.5, 0.5, 0.5]), 3, w),
                room=_get(o, "room", str, w, None),
                color=_rgb(o["color"], w + ".color") if "color" in o else None,
            )
        )
    wd = data.get("walkable", {})
    w = f"{source} [walkable]"
    defaults = WalkableParams()
    walkable = WalkableParams(
        resolution=float(_get(wd, "resolution", int | float, w, defaults.resolution)),
        robot_radius=float(_get(wd, "robot_radius", int | float, w, defaults.robot_radius)),
        height_band=_vec(_get(wd, "height_band", list, w, list(defaults.height_band)), 2, w),
        floor_tolerance=float(
            _get(wd, "floor_tolerance", int | float, w, defaults.floor_tolerance)
        ),
        close_holes=float(_get(wd, "close_holes", int | float, w, defaults.close_holes)),
    )
    start = None
    if "start" in data:
        s = data["start"]
        start = (
            float(_get(s, "x", int | float, f"{source} [start]")),
            float(_get(s, "y", int | float, f"{source} [start]")),
            math.radians(float(_get(s, "yaw_deg", int | float, f"{source} [start]", 0.0))),
        )
    episodes = None
    if "episodes" in data:
        ep = Path(_get(data["episodes"], "file", str, f"{source} [episodes]"))
        episodes = ep if ep.is_absolute() else folder / ep
    rooms = tuple(Room(r.name, r.min_xy, r.max_xy) for r in proc.rooms) if proc else ()
    return SceneConfig(
        name=str(data.get("name", folder.name)),
        folder=folder,
        mesh=mesh,
        procedural=proc,
        objects=tuple(objects),
        rooms=rooms,
        walkable=walkable,
        start=start,
        episodes=episodes,
        description=str(data.get("description", "")),
        episode_specs=tuple(data.get("episode_specs", [])),
    )


def load_config(path: str | Path) -> SceneConfig:
    """Read and validate a ``scene.toml`` (or a folder containing one)."""
    p = Path(path)
    if p.is_dir():
        p = p / "scene.toml"
    if not p.is_file():
        raise SceneFileNotFoundError(f"scene config not found: {p}")
    return parse_config(read_toml(p, what="scene config"), p.parent, str(p))
