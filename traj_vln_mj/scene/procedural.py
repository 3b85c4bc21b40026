"""Procedural apartments: a layout spec -> textured trimesh scene -> GLB file (y-up, glTF spec).

Layout frame: world, z up, metres; rooms are axis-aligned rectangles that share edges; a doorway
is an opening centred on a shared (or outer) room edge. Walls are drawn as inward-facing quads per
room (each room has its own wallpaper), with jambs and lintels at doorways; floors and ceilings
are quads per room. Furniture is built from textured boxes/cylinders in a local frame
(x = width, y = depth, back at -y, z up) rotated by ``yaw`` (rad, about z) and placed at ``at``.

The GLB is written y-up as glTF requires: every mesh hangs under a node whose transform is
``yup_T_zup`` (a node transform the importer must honour), so loading the generated file through
:func:`traj_vln_mj.scene.mesh_import.import_mesh` exercises the same path as an external scan.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.scene import cache as cache_mod
from traj_vln_mj.scene.textures import TILE_SIZE_M, make_texture

XY = tuple[float, float]
RGB = tuple[int, int, int]
GENERATOR_VERSION = "3"
DOOR_HEIGHT = 2.1
YUP_T_ZUP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


@dataclass(frozen=True)
class RoomSpec:
    """A rectangular room: name, corners (world m), floor pattern/colour and wall colour."""

    name: str
    min_xy: XY
    max_xy: XY
    floor: str = "wood"
    floor_color: RGB = (150, 105, 65)
    wall: str = "wallpaper"
    wall_color: RGB = (220, 210, 185)


@dataclass(frozen=True)
class DoorwaySpec:
    """An opening of ``width`` m centred at ``at`` (world xy) on a room edge."""

    at: XY
    width: float = 1.1


@dataclass(frozen=True)
class FurnitureSpec:
    """A piece of furniture: ``kind`` (see FURNITURE), position ``at`` (world xy, m), ``yaw`` (rad).

    label: semantic label (default: kind with '_' -> ' '); size: (w, d, h) m override.
    color: RGB override of the main material.
    """

    kind: str
    at: XY
    yaw: float = 0.0
    label: str | None = None
    size: tuple[float, float, float] | None = None
    color: RGB | None = None


@dataclass(frozen=True)
class ApartmentSpec:
    """A whole procedural layout (world z up, metres)."""

    rooms: tuple[RoomSpec, ...]
    doorways: tuple[DoorwaySpec, ...] = ()
    furniture: tuple[FurnitureSpec, ...] = ()
    wall_height: float = 2.6
    wall_thickness: float = 0.1
    seed: int = 0

    def digest(self) -> str:
        """Content hash of the spec (cache key of the generated GLB)."""
        return cache_mod.hash_bytes(
            [GENERATOR_VERSION.encode(), json.dumps(asdict(self), sort_keys=True).encode()]
        )


@dataclass(frozen=True)
class PlacedObject:
    """Semantic object of a generated layout: world AABB centre and full extent (m), the room it
    stands in, and ``color``: sRGB 0-255 of its main material (the spec's override or the kind's
    default, see :data:`FURNITURE`)."""

    label: str
    position: np.ndarray
    extent: np.ndarray
    room: str | None
    color: RGB | None = None


# ----------------------------------------------------------------------------- geometry builder


@dataclass(frozen=True)
class Material:
    """A procedural material: texture pattern, tint and texture size (px)."""

    pattern: str
    color: RGB
    size: int = 256


class _Builder:
    """Accumulates triangles per material with UVs (trimesh convention: v = 0 at image bottom)."""

    def __init__(self) -> None:
        self.verts: dict[str, list[np.ndarray]] = {}
        self.uvs: dict[str, list[np.ndarray]] = {}
        self.faces: dict[str, list[np.ndarray]] = {}
        self.count: dict[str, int] = {}
        self.materials: dict[str, Material] = {}

    def material(self, name: str, pattern: str, color: Sequence[int], size: int = 256) -> str:
        red, green, blue = (int(c) for c in color)
        self.materials.setdefault(name, Material(pattern, (red, green, blue), size))
        return name

    def add(self, mat: str, verts: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> None:
        n = self.count.get(mat, 0)
        self.verts.setdefault(mat, []).append(np.asarray(verts, float))
        self.uvs.setdefault(mat, []).append(np.asarray(uv, float))
        self.faces.setdefault(mat, []).append(np.asarray(faces, np.int64) + n)
        self.count[mat] = n + len(verts)

    def quad(self, mat: str, corners: np.ndarray, uv: np.ndarray | None = None) -> None:
        """Quad p0..p3, counter-clockwise seen from the side its normal points to."""
        c = np.asarray(corners, float)
        if uv is None:
            uv = self._planar_uv(mat, c)
        self.add(mat, c, np.array([[0, 1, 2], [0, 2, 3]]), uv)

    def _planar_uv(self, mat: str, c: np.ndarray) -> np.ndarray:
        tile = TILE_SIZE_M.get(self.materials[mat].pattern, 1.0)
        e1, e2 = c[1] - c[0], c[3] - c[0]
        l1, l2 = np.linalg.norm(e1), np.linalg.norm(e2)
        if tile <= 0:
            return np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
        d1 = e1 / max(l1, 1e-9)
        d2 = e2 / max(l2, 1e-9)
        base = np.array([c[0] @ d1, c[0] @ d2]) if abs(d2[2]) < 0.5 else np.array([c[0] @ d1, 0])
        local = np.stack([(c - c[0]) @ d1, (c - c[0]) @ d2], 1) + base
        return local / tile

    def box(
        self, mat: str, center: Sequence[float], size: Sequence[float], world_T_local: np.ndarray
    ) -> None:
        """Axis-aligned box in the local frame (centre, full size, m), mapped by world_T_local."""
        cx, cy, cz = center
        sx, sy, sz = (s / 2 for s in size)
        x0, x1, y0, y1, z0, z1 = cx - sx, cx + sx, cy - sy, cy + sy, cz - sz, cz + sz
        quads = [
            [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],  # top (+z)
            [(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)],  # bottom (-z)
            [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],  # -y
            [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],  # +y
            [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],  # +x
            [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],  # -x
        ]
        for q in quads:
            local = np.asarray(q, float)
            world = local @ world_T_local[:3, :3].T + world_T_local[:3, 3]
            self.quad(mat, world, self._planar_uv(mat, local))

    def cylinder(
        self,
        mat: str,
        center: Sequence[float],
        radius: float,
        height: float,
        world_T_local: np.ndarray,
        sections: int = 16,
    ) -> None:
        """Vertical cylinder (local centre, m) with side and cap faces."""
        m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
        v = np.asarray(m.vertices) + np.asarray(center, float)
        ang = np.arctan2(v[:, 1] - center[1], v[:, 0] - center[0])
        uv = np.stack([ang / (2 * np.pi) * 2 * np.pi * radius, v[:, 2]], 1)
        world = v @ world_T_local[:3, :3].T + world_T_local[:3, 3]
        self.add(
            mat,
            world,
            np.asarray(m.faces),
            uv / max(TILE_SIZE_M.get(self.materials[mat].pattern, 1.0), 1e-3),
        )

    def blob(
        self, mat: str, center: Sequence[float], radius: float, world_T_local: np.ndarray
    ) -> None:
        """Icosphere (foliage) with planar UVs."""
        m = trimesh.creation.icosphere(subdivisions=1, radius=radius)
        v = np.asarray(m.vertices) + np.asarray(center, float)
        world = v @ world_T_local[:3, :3].T + world_T_local[:3, 3]
        self.add(mat, world, np.asarray(m.faces), v[:, [0, 2]] * 2 + v[:, [1, 1]])


def _pose(at: XY, yaw: float) -> np.ndarray:
    """world_T_local = [Rz(yaw) | (x, y, 0)]."""
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = at
    return t


# ----------------------------------------------------------------------------- furniture


def _fabric(b: _Builder, color: RGB) -> str:
    return b.material(f"fabric_{color[0]}_{color[1]}_{color[2]}", "fabric", color)


def _wood(b: _Builder, color: RGB | None = None) -> str:
    c = color or (120, 80, 50)
    return b.material(f"wood_{c[0]}_{c[1]}_{c[2]}", "wood", c)


def _paint(b: _Builder, color: RGB) -> str:
    return b.material(f"paint_{color[0]}_{color[1]}_{color[2]}", "noise", color, size=128)


def _legs(
    b: _Builder, mat: str, w: float, d: float, h: float, t: np.ndarray, s: float = 0.06
) -> None:
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box(mat, (sx * (w / 2 - s), sy * (d / 2 - s), h / 2), (s, s, h), t)


def _sofa(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    m = _fabric(b, color)
    b.box(m, (0, 0.05, 0.21), (w - 0.3, d - 0.1, 0.42), t)
    b.box(m, (0, -d / 2 + 0.1, h / 2), (w, 0.2, h), t)
    for sx in (-1, 1):
        b.box(m, (sx * (w / 2 - 0.1), 0, 0.3), (0.2, d, 0.6), t)


def _table(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    m = _wood(b, color)
    b.box(m, (0, 0, h - 0.025), (w, d, 0.05), t)
    _legs(b, m, w, d, h - 0.05, t)


def _chair(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    m = _wood(b, color)
    b.box(m, (0, 0, 0.45), (w, d, 0.05), t)
    b.box(m, (0, -d / 2 + 0.03, (0.45 + h) / 2), (w, 0.05, h - 0.45), t)
    _legs(b, m, w, d, 0.43, t, 0.04)


def _bed(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(_wood(b), (0, 0, 0.2), (w, d, 0.4), t)
    b.box(_fabric(b, color), (0, 0.05, 0.5), (w - 0.1, d - 0.2, 0.2), t)
    b.box(_fabric(b, (240, 240, 245)), (0, -d / 2 + 0.35, 0.65), (w - 0.5, 0.35, 0.12), t)
    b.box(_wood(b), (0, -d / 2 + 0.04, h / 2), (w, 0.08, h), t)


def _fireplace(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    s = b.material("stone", "stone", color)
    b.box(s, (-w / 2 + 0.2, 0, h / 2), (0.4, d, h), t)
    b.box(s, (w / 2 - 0.2, 0, h / 2), (0.4, d, h), t)
    b.box(s, (0, 0, h - 0.2), (w - 0.8, d, 0.4), t)
    b.box(_paint(b, (25, 20, 20)), (0, -d / 2 + 0.05, (h - 0.4) / 2), (w - 0.8, 0.1, h - 0.4), t)
    b.box(_wood(b, (90, 60, 40)), (0, 0.05, h + 0.03), (w + 0.2, d + 0.1, 0.06), t)


def _counter(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(_paint(b, color), (0, 0, (h - 0.04) / 2), (w, d, h - 0.04), t)
    b.box(
        b.material("countertop", "stone", (70, 70, 75)),
        (0, 0.01, h - 0.02),
        (w + 0.02, d + 0.02, 0.04),
        t,
    )


def _cabinet(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(_paint(b, color), (0, 0, h / 2), (w, d, h), t)


def _bookshelf(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    m = _wood(b, color)
    for sx in (-1, 1):
        b.box(m, (sx * (w / 2 - 0.02), 0, h / 2), (0.04, d, h), t)
    b.box(m, (0, d / 2 - 0.01, h / 2), (w, 0.02, h), t)
    rng = np.random.default_rng(int(abs(t[0, 3] * 1000 + t[1, 3] * 7)))
    for k in range(5):
        z = 0.02 + k * (h - 0.04) / 4
        b.box(m, (0, 0, z), (w - 0.08, d, 0.03), t)
        if k < 4:
            x = -w / 2 + 0.06
            while x < w / 2 - 0.12:
                bw = rng.uniform(0.03, 0.07)
                bh = rng.uniform(0.18, 0.28)
                col = BOOK_COLORS[int(rng.integers(len(BOOK_COLORS)))]
                b.box(_paint(b, col), (x + bw / 2, 0, z + 0.015 + bh / 2), (bw, d - 0.06, bh), t)
                x += bw + 0.005


BOOK_COLORS: tuple[RGB, ...] = (
    (150, 40, 40),
    (40, 70, 130),
    (200, 170, 60),
    (50, 110, 60),
    (220, 215, 200),
    (60, 50, 45),
)


def _tv(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    _cabinet(b, w, d, 0.5, t, color)
    b.box(_paint(b, (15, 15, 18)), (0, 0, 0.5 + 0.35), (w * 0.8, 0.05, 0.6), t)


def _door(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(_wood(b, color), (0, 0, h / 2), (w, d, h), t)
    b.box(_paint(b, (200, 190, 120)), (w / 2 - 0.08, -d / 2 - 0.03, 1.0), (0.1, 0.04, 0.03), t)


def _rug(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(b.material(f"rug_{color}", "rug", color), (0, 0, h / 2), (w, d, h), t)


def _plant(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.cylinder(
        b.material("terracotta", "noise", (170, 90, 60), 128), (0, 0, 0.18), w * 0.4, 0.36, t
    )
    leaf = b.material("leaves", "noise", color, 128)
    for dx, dy, dz, r in (
        (0, 0, h - 0.25, 0.25),
        (0.12, 0.05, h - 0.45, 0.2),
        (-0.1, -0.08, h - 0.5, 0.2),
    ):
        b.blob(leaf, (dx, dy, dz), r, t)
    b.cylinder(_wood(b, (90, 70, 40)), (0, 0, (0.36 + h - 0.4) / 2), 0.02, h - 0.76, t, 6)


def _box(b: _Builder, w: float, d: float, h: float, t: np.ndarray, color: RGB) -> None:
    b.box(_paint(b, color), (0, 0, h / 2), (w, d, h), t)


FurnitureBuilder = Callable[[_Builder, float, float, float, np.ndarray, RGB], None]
"""Adds one furniture kind to a builder: (builder, w, d, h m, world_T_object 4x4, colour)."""

# kind -> (builder, default size (w, d, h) in metres, default colour of the main material: sRGB)
FURNITURE: dict[str, tuple[FurnitureBuilder, tuple[float, float, float], RGB]] = {
    "sofa": (_sofa, (2.0, 0.9, 0.85), (80, 95, 130)),
    "armchair": (_sofa, (0.95, 0.9, 0.85), (80, 95, 130)),
    "coffee_table": (_table, (1.1, 0.6, 0.42), (120, 80, 50)),
    "dining_table": (_table, (1.6, 0.9, 0.76), (120, 80, 50)),
    "chair": (_chair, (0.45, 0.45, 0.92), (100, 65, 40)),
    "bed": (_bed, (1.6, 2.1, 1.0), (230, 225, 215)),
    "nightstand": (_cabinet, (0.45, 0.4, 0.55), (200, 180, 150)),
    "wardrobe": (_cabinet, (1.2, 0.6, 2.0), (225, 220, 210)),
    "fireplace": (_fireplace, (1.6, 0.45, 1.1), (140, 120, 110)),
    "kitchen_counter": (_counter, (2.4, 0.62, 0.9), (235, 235, 228)),
    "fridge": (_cabinet, (0.7, 0.7, 1.8), (235, 238, 240)),
    "bookshelf": (_bookshelf, (1.0, 0.35, 1.8), (110, 75, 45)),
    "tv": (_tv, (1.4, 0.45, 1.2), (60, 55, 50)),
    "door": (_door, (0.9, 0.05, 2.05), (160, 120, 80)),
    "rug": (_rug, (2.0, 1.4, 0.01), (150, 40, 45)),
    "plant": (_plant, (0.45, 0.45, 1.1), (60, 120, 50)),
    "box": (_box, (0.6, 0.6, 0.6), (170, 150, 120)),
    "desk": (_table, (1.2, 0.6, 0.75), (120, 80, 50)),
}


# ----------------------------------------------------------------------------- layout


def _room_of(rooms: Sequence[RoomSpec], xy: Sequence[float]) -> str | None:
    for r in rooms:
        if r.min_xy[0] <= xy[0] <= r.max_xy[0] and r.min_xy[1] <= xy[1] <= r.max_xy[1]:
            return r.name
    return None


def _edges(room: RoomSpec, half_t: float) -> list[tuple[str, float, float, float, int, float]]:
    """The 4 inner wall lines of a room: (fixed axis, fixed coord (inner face), lo, hi, normal)."""
    (x0, y0), (x1, y1) = room.min_xy, room.max_xy
    return [
        ("y", y0, x0, x1, +1, y0 + half_t),
        ("y", y1, x0, x1, -1, y1 - half_t),
        ("x", x0, y0, y1, +1, x0 + half_t),
        ("x", x1, y0, y1, -1, x1 - half_t),
    ]


def _openings(
    doorways: Sequence[DoorwaySpec], axis: str, line: float, lo: float, hi: float, tol: float
) -> list[tuple[float, float]]:
    """Doorway intervals (along the wall) on the edge ``axis = line`` within [lo, hi]."""
    out = []
    for d in doorways:
        on = d.at[1] if axis == "y" else d.at[0]
        along = d.at[0] if axis == "y" else d.at[1]
        if abs(on - line) <= tol and lo < along < hi:
            out.append((along - d.width / 2, along + d.width / 2))
    return sorted(out)


def _wall_quad(
    b: _Builder,
    mat: str,
    axis: str,
    inner: float,
    normal: int,
    a: float,
    c: float,
    z0: float,
    z1: float,
) -> None:
    """Vertical quad on the line axis=inner, along-wall [a, c], z in [z0, z1], facing ``normal``."""
    if c - a <= 1e-6 or z1 - z0 <= 1e-6:
        return
    if axis == "y":  # wall along x, normal along +-y
        p = [(a, inner, z0), (c, inner, z0), (c, inner, z1), (a, inner, z1)]
        if normal > 0:
            p = [p[1], p[0], p[3], p[2]]
    else:  # wall along y, normal along +-x
        p = [(inner, c, z0), (inner, a, z0), (inner, a, z1), (inner, c, z1)]
        if normal > 0:
            p = [p[1], p[0], p[3], p[2]]
    tile = TILE_SIZE_M.get(b.materials[mat].pattern, 1.0) or 1.0
    q = np.asarray(p, float)
    along = q[:, 0] if axis == "y" else q[:, 1]
    uv = np.stack([along / tile, q[:, 2] / tile], 1)
    b.quad(mat, q, uv)


def build_apartment(spec: ApartmentSpec) -> tuple[_Builder, tuple[PlacedObject, ...]]:
    """Generate the geometry (per material) and semantic objects of a layout."""
    if not spec.rooms:
        raise ConfigError("procedural layout has no rooms; add [[procedural.rooms]] entries")
    b = _Builder()
    ht = spec.wall_thickness / 2
    hgt = spec.wall_height
    trim = b.material("trim", "noise", (235, 232, 225), 128)
    ceil = b.material("ceiling", "noise", (245, 245, 242), 128)
    for r in spec.rooms:
        (x0, y0), (x1, y1) = r.min_xy, r.max_xy
        if not (x1 > x0 and y1 > y0):
            raise ConfigError(f"room {r.name!r}: max {r.max_xy} must exceed min {r.min_xy}")
        fm = b.material(f"floor_{r.floor}_{r.floor_color}", r.floor, r.floor_color, 512)
        b.quad(fm, np.array([(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)], float))
        b.quad(ceil, np.array([(x0, y0, hgt), (x0, y1, hgt), (x1, y1, hgt), (x1, y0, hgt)], float))
        wm = b.material(f"wall_{r.wall}_{r.wall_color}", r.wall, r.wall_color, 256)
        for axis, line, lo, hi, normal, inner in _edges(r, ht):
            a0, a1 = lo + ht, hi - ht
            cursor = a0
            for oa, ob in _openings(spec.doorways, axis, line, lo, hi, spec.wall_thickness):
                _wall_quad(b, wm, axis, inner, normal, cursor, oa, 0.0, hgt)
                _wall_quad(b, wm, axis, inner, normal, oa, ob, DOOR_HEIGHT, hgt)
                # jambs: faces across this room's half of the wall thickness
                for along in (oa, ob):
                    if axis == "y":
                        q = [
                            (along, line, 0),
                            (along, inner, 0),
                            (along, inner, DOOR_HEIGHT),
                            (along, line, DOOR_HEIGHT),
                        ]
                    else:
                        q = [
                            (line, along, 0),
                            (inner, along, 0),
                            (inner, along, DOOR_HEIGHT),
                            (line, along, DOOR_HEIGHT),
                        ]
                    jamb = np.asarray(q, float)
                    b.quad(trim, jamb)  # double-sided: both windings
                    b.quad(trim, jamb[[1, 0, 3, 2]])
                cursor = ob
            _wall_quad(b, wm, axis, inner, normal, cursor, a1, 0.0, hgt)
    objects: list[PlacedObject] = []
    for f in spec.furniture:
        if f.kind not in FURNITURE:
            raise UnknownNameError("furniture kind", f.kind, FURNITURE)
        fn, default, default_color = FURNITURE[f.kind]
        w, d, h = f.size or default
        t = _pose(f.at, f.yaw)
        red, green, blue = (int(c) for c in (f.color or default_color))
        color = (red, green, blue)
        fn(b, w, d, h, t, color)
        corners = np.array([[sx * w / 2, sy * d / 2] for sx in (-1, 1) for sy in (-1, 1)])
        wc = corners @ t[:2, :2].T + t[:2, 3]
        lo, hi = wc.min(0), wc.max(0)
        objects.append(
            PlacedObject(
                label=f.label or f.kind.replace("_", " "),
                position=np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, h / 2]),
                extent=np.array([hi[0] - lo[0], hi[1] - lo[1], h]),
                room=_room_of(spec.rooms, f.at),
                color=color,
            )
        )
    return b, tuple(objects)


def to_trimesh_scene(builder: _Builder, seed: int = 0) -> trimesh.Scene:
    """One textured mesh per material, each under a node with transform ``yup_T_zup`` (glTF)."""
    scene = trimesh.Scene()
    for k, (name, mat) in enumerate(builder.materials.items()):
        if name not in builder.verts:
            continue
        tex = make_texture(mat.pattern, mat.color, seed=seed + k, size=mat.size)
        material = trimesh.visual.material.PBRMaterial(
            name=name,
            baseColorTexture=Image.fromarray(tex),
            baseColorFactor=[255, 255, 255, 255],
            metallicFactor=0.0,
            roughnessFactor=0.9,
        )
        v = np.concatenate(builder.verts[name])
        uv = np.concatenate(builder.uvs[name])
        faces = np.concatenate(builder.faces[name])
        mesh = trimesh.Trimesh(
            vertices=v,
            faces=faces,
            process=False,
            visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
        )
        scene.add_geometry(mesh, geom_name=name, node_name=f"node_{name}", transform=YUP_T_ZUP)
    return scene


def generate_glb(spec: ApartmentSpec, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Generate (or reuse from the cache) the GLB of a layout; returns its path (y-up)."""
    root = cache_mod.cache_root(cache_dir)
    key = spec.digest()
    entry = cache_mod.lookup(root, "procedural", key)
    if entry is None:
        builder, _ = build_apartment(spec)
        data = to_trimesh_scene(builder, spec.seed).export(file_type="glb")
        entry = cache_mod.write_entry(
            root, "procedural", key, lambda d: (d / "apartment.glb").write_bytes(data)
        )
    return entry / "apartment.glb"


def placed_objects(spec: ApartmentSpec) -> tuple[PlacedObject, ...]:
    """Semantic objects of a layout (no geometry export)."""
    return build_apartment(spec)[1]
