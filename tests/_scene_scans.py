"""Generated scan-like scenes for the up-axis, storey and reachability tests (z-up world, m).

Nothing binary is committed: each test writes the file it needs into its tmp_path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from traj_vln_mj.scene.mesh_import import up_rotation


def box(size, center) -> trimesh.Trimesh:
    """A closed axis-aligned box (outward normals): full ``size`` (3,), centre (3,), m."""
    return trimesh.creation.box(size, trimesh.transformations.translation_matrix(center))


def quad(corners) -> trimesh.Trimesh:
    """One planar quad (4 corners, counter-clockwise seen from its front side)."""
    return trimesh.Trimesh(np.asarray(corners, float), [[0, 1, 2], [0, 2, 3]], process=False)


def furniture(x0: float, y0: float, z0: float = 0.0) -> list[trimesh.Trimesh]:
    """A table (top 0.72-0.75 m on four legs), a sofa, a bed and a wardrobe near (x0, y0)."""
    out = [box((1.2, 0.8, 0.03), (x0 + 1.0, y0 + 1.0, z0 + 0.735))]
    for dx in (-0.55, 0.55):
        for dy in (-0.35, 0.35):
            out.append(box((0.05, 0.05, 0.72), (x0 + 1.0 + dx, y0 + 1.0 + dy, z0 + 0.36)))
    out.append(box((2.0, 0.9, 0.45), (x0 + 3.2, y0 + 0.6, z0 + 0.225)))  # sofa seat
    out.append(box((2.0, 0.2, 0.85), (x0 + 3.2, y0 + 0.15, z0 + 0.425)))  # sofa back
    out.append(box((1.6, 2.0, 0.5), (x0 + 1.0, y0 + 2.9, z0 + 0.25)))  # bed
    out.append(box((1.0, 0.6, 2.0), (x0 + 4.4, y0 + 3.6, z0 + 1.0)))  # wardrobe
    return out


def walls(x0: float, y0: float, sx: float, sy: float, z0: float, height: float) -> list:
    """Four 0.1 m thick walls around [x0, x0+sx] x [y0, y0+sy], from z0 up ``height``."""
    t = 0.1
    zc = z0 + height / 2
    return [
        box((sx, t, height), (x0 + sx / 2, y0 - t / 2, zc)),
        box((sx, t, height), (x0 + sx / 2, y0 + sy + t / 2, zc)),
        box((t, sy, height), (x0 - t / 2, y0 + sy / 2, zc)),
        box((t, sy, height), (x0 + sx + t / 2, y0 + sy / 2, zc)),
    ]


def scan_room(*, furnished: bool = True, ceiling: bool = False) -> trimesh.Trimesh:
    """A 5 x 4 m room like a phone scan: a floor surface, walls 2.6 m, optional ceiling."""
    sx, sy, h = 5.0, 4.0, 2.6
    parts = [quad([[0, 0, 0], [sx, 0, 0], [sx, sy, 0], [0, sy, 0]])]
    parts += walls(0.0, 0.0, sx, sy, 0.0, h)
    if ceiling:
        parts.append(quad([[0, 0, h], [0, sy, h], [sx, sy, h], [sx, 0, h]]))
    if furnished:
        parts += furniture(0.0, 0.0)
    return trimesh.util.concatenate(parts)


def two_storey(*, furnished: bool = True) -> trimesh.Trimesh:
    """A 6 x 5 m two-storey house: 0.2 m slabs with tops at z = 0 and 3.0 m, a roof at 5.9 m."""
    sx, sy = 6.0, 5.0
    parts = []
    for k, z in enumerate((0.0, 3.0)):
        parts.append(box((sx, sy, 0.2), (sx / 2, sy / 2, z - 0.1)))
        parts += walls(0.0, 0.0, sx, sy, z, 2.7)
        if furnished:
            parts += furniture(0.3 + 0.2 * k, 0.3, z)
    parts.append(box((sx, sy, 0.2), (sx / 2, sy / 2, 5.9)))
    return trimesh.util.concatenate(parts)


def slab_with_table_and_box() -> trimesh.Trimesh:
    """A 6 x 6 m floor slab (top z = 0), a table at (1.5, 4.5) and a tall closed box at (4, 3)."""
    parts = [box((6.0, 6.0, 0.1), (3.0, 3.0, -0.05))]
    parts.append(box((1.2, 0.8, 0.04), (1.5, 4.5, 0.73)))
    for dx in (-0.55, 0.55):
        for dy in (-0.35, 0.35):
            parts.append(box((0.05, 0.05, 0.71), (1.5 + dx, 4.5 + dy, 0.355)))
    parts.append(box((1.6, 1.6, 2.0), (4.0, 3.0, 1.0)))  # closed: its inside is floor, unreachable
    return trimesh.util.concatenate(parts)


def in_file_frame(mesh: trimesh.Trimesh, up_axis: str, scale: float = 1.0) -> trimesh.Trimesh:
    """Copy of a z-up world mesh expressed in a file frame whose up axis is ``up_axis``."""
    file_R_world = up_rotation(up_axis).T
    v = np.asarray(mesh.vertices) @ file_R_world.T / scale
    return trimesh.Trimesh(v, np.asarray(mesh.faces), process=False)


def write_mesh(path: Path, mesh: trimesh.Trimesh) -> Path:
    """Write ``mesh`` as-is (no node transform) in the format of ``path``'s suffix."""
    data = mesh.export(file_type=path.suffix.lstrip("."))
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


# ----------------------------------------------------------------------------- scan-like rooms
# What real scans look like and the rooms above do not: an uneven, noisy floor with holes (and
# none under furniture, which the camera never saw), thick walls with a doorway, open-bottomed
# furniture and clutter, no ceiling or a partial or holed one, rooms much longer than wide whose
# walls have more area than the floor, 5 mm vertex noise and 30 % of faces wound the other way.


def _sheet(
    u: np.ndarray, v: np.ndarray, keep: np.ndarray, point, rng: np.random.Generator, noise: float
) -> trimesh.Trimesh:
    """A grid sheet over cell corners ``u`` x ``v`` (1-D, m) with cells ``keep`` (len(v)-1,
    len(u)-1) bool; ``point(U, V) -> (N, 3)`` places corners; ``noise`` (m) jitters them."""
    uu, vv = np.meshgrid(u, v)
    verts = point(uu.ravel(), vv.ravel()) + rng.normal(0.0, noise, (uu.size, 3))
    idx = np.arange(uu.size).reshape(uu.shape)
    a, b = idx[:-1, :-1][keep], idx[:-1, 1:][keep]
    c, d = idx[1:, 1:][keep], idx[1:, :-1][keep]
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(verts, faces, process=False)


def _open_box(size, center) -> trimesh.Trimesh:
    """A box without its bottom face (a scan never sees under furniture standing on the floor),
    cut into triangles of at most 0.3 m (scans are evenly tessellated)."""
    b = box(size, center)
    n = np.asarray(b.face_normals)
    m = trimesh.Trimesh(b.vertices, np.asarray(b.faces)[n[:, 2] > -0.5], process=False)
    return m.subdivide_to_size(0.3, max_iter=8)


def _inside(size, center, sx: float, sy: float) -> tuple[tuple, tuple]:
    """(size, centre) of a box shrunk and moved to stand within [0.02, s - 0.02] in x and y."""
    size, center = list(size), list(center)
    for i, s in ((0, sx), (1, sy)):
        size[i] = min(size[i], s - 0.04)
        center[i] = float(np.clip(center[i], 0.02 + size[i] / 2, s - 0.02 - size[i] / 2))
    return tuple(size), tuple(center)


def _furnish(sx: float, sy: float, kind: str, rng: np.random.Generator) -> list:
    """Furniture (open-bottomed boxes) and clutter for a sx x sy room; footprints for the holes.

    kind: "living" (sofa, table, shelves, armchair, TV bench), "bedroom" (bed, wardrobe, desk and
    chair), "study" (bookcases along one wall, a desk), "corridor" (a bench and a cabinet along
    one wall, a shoe rack and a plant along the other) or "sparse" (a bench and a cabinet along one
    wall only).
    Returns (meshes, footprints [(x0, y0, x1, y1)]).
    """
    items: list[tuple[tuple, tuple]] = []  # (size, centre) of open boxes, z of base = 0
    if kind == "living":
        items += [((2.2, 0.9, 0.45), (0.25 * sx, 0.55, 0.225))]  # sofa seat
        items += [((2.2, 0.25, 0.9), (0.25 * sx, 0.2, 0.45))]  # sofa back
        items += [((1.0, 0.6, 0.42), (0.25 * sx, 1.8, 0.21))]  # coffee table
        items += [((0.9, 0.9, 0.45), (0.6 * sx, 0.6, 0.225))]  # armchair
        items += [((1.8, 0.45, 0.55), (0.5 * sx, sy - 0.3, 0.275))]  # TV bench
        items += [((0.9, 0.35, 1.9), (sx - 0.3, 0.3 * sy, 0.95))]  # shelves
        items += [((1.4, 0.9, 0.75), (0.75 * sx, 0.6 * sy, 0.375))]  # dining table (solid)
    elif kind == "bedroom":
        items += [((1.6, 2.0, 0.55), (1.0, 1.1, 0.275))]  # bed
        items += [((1.6, 0.12, 1.0), (1.0, 0.06, 0.5))]  # headboard
        items += [((1.2, 0.6, 2.1), (sx - 0.8, sy - 0.35, 1.05))]  # wardrobe
        items += [((1.2, 0.6, 0.74), (0.55 * sx, sy - 0.35, 0.37))]  # desk
        items += [((0.45, 0.45, 0.46), (0.55 * sx, sy - 0.9, 0.23))]  # chair
        items += [((0.45, 0.4, 0.5), (2.05, 0.3, 0.25))]  # night stand
    elif kind == "study":
        n = int(sy // 0.9)
        for k in range(n):  # bookcases along the wall x = 0, shelf boards every 0.38 m
            y = 0.45 + 0.9 * k
            items += [((0.35, 0.85, 2.2), (0.2, y, 1.1))]
            items += [((0.3, 0.8, 0.02), (0.37, y, z)) for z in (0.4, 0.78, 1.16, 1.54, 1.92)]
        items += [((0.7, 1.4, 0.74), (sx - 0.4, 0.5 * sy, 0.37))]  # desk by the far wall
        items += [((0.45, 0.45, 0.46), (sx - 1.0, 0.5 * sy, 0.23))]  # chair
    elif kind == "corridor":
        items += [((1.5, 0.4, 0.45), (0.3 * sx, 0.2, 0.225))]  # bench along y = 0
        items += [((0.6, 0.4, 1.2), (0.7 * sx, 0.2, 0.6))]  # cabinet
        items += [((1.0, 0.35, 0.5), (0.5 * sx, sy - 0.2, 0.25))]  # shoe rack along y = sy
        items += [((0.4, 0.4, 0.6), (0.15 * sx, sy - 0.25, 0.3))]  # plant pot
    else:
        items += [((1.5, 0.4, 0.45), (0.3 * sx, 0.25, 0.225))]  # bench along y = 0
        items += [((0.6, 0.4, 1.2), (0.7 * sx, 0.25, 0.6))]  # cabinet
    items = [_inside(s, c, sx, sy) for s, c in items]
    meshes = [_open_box(s, c) for s, c in items]
    feet = [(c[0] - s[0] / 2, c[1] - s[1] / 2, c[0] + s[0] / 2, c[1] + s[1] / 2) for s, c in items]
    tops = [(s, c) for s, c in items if s[2] < 1.0 and s[0] * s[1] > 0.3]
    for _ in range(
        12 if kind not in ("sparse", "corridor") else 3
    ):  # clutter on tops and on the floor
        w = rng.uniform(0.08, 0.35, 3)
        if tops and rng.random() < 0.6:
            s, c = tops[rng.integers(len(tops))]
            x = c[0] + rng.uniform(-0.35, 0.35) * s[0]
            y = c[1] + rng.uniform(-0.35, 0.35) * s[1]
            z0 = c[2] + s[2] / 2
        else:
            x, y, z0 = rng.uniform(0.4, sx - 0.4), rng.uniform(0.4, sy - 0.4), 0.0
        meshes.append(_open_box(w, (x, y, z0 + w[2] / 2)))
        if z0 == 0.0:
            feet.append((x - w[0] / 2, y - w[1] / 2, x + w[0] / 2, y + w[1] / 2))
    return meshes, feet


def _thick_walls(
    sx: float, sy: float, h: float, t: float, missing: float = 0.0, doorway: bool = True
) -> list:
    """Walls ``t`` m thick outside [0, sx] x [0, sy], ``h`` high; a 0.9 x 2.0 m doorway in x = sx
    (or a closed door flush with the wall) and a 1.2 m wide window (0.9-2.0 m) in y = sy, as
    gaps between boxes. The wall x = 0 is only ``(1 - missing) * h`` high (the wall behind the
    scanner, seen only near the floor)."""
    low = max((1.0 - missing) * h, 0.0)
    out = [box((sx + 2 * t, t, h), (sx / 2, -t / 2, h / 2))]
    if low > 0:
        out.append(box((t, sy, low), (-t / 2, sy / 2, low / 2)))
    d0, d1 = 0.3 * sy, 0.3 * sy + 0.9  # doorway in the wall x = sx
    out += [box((t, d0, h), (sx + t / 2, d0 / 2, h / 2))]
    out += [box((t, sy - d1, h), (sx + t / 2, (d1 + sy) / 2, h / 2))]
    out += [box((t, 0.9, h - 2.0), (sx + t / 2, (d0 + d1) / 2, (h + 2.0) / 2))]
    if not doorway:
        out += [box((t, 0.9, 2.0), (sx + t / 2, (d0 + d1) / 2, 1.0))]
    w0, w1 = 0.5 * sx - 0.6, 0.5 * sx + 0.6  # window in the wall y = sy
    y = sy + t / 2
    out += [box((w0 + t, t, h), ((w0 - t) / 2, y, h / 2))]
    out += [box((sx - w1 + t, t, h), ((w1 + sx + t) / 2, y, h / 2))]
    out += [
        box((1.2, t, 0.9), (0.5 * sx, y, 0.45)),
        box((1.2, t, h - 2.0), (0.5 * sx, y, 1.0 + h / 2)),
    ]
    return out


def scan_like(
    *,
    size: tuple[float, float] = (5.0, 4.0),
    height: float = 2.6,
    ceiling: str = "none",
    furniture_kind: str = "living",
    wall_thickness: float = 0.25,
    floor_holes: float = 0.15,
    missing_wall: float = 0.0,
    floor_noise: float = 0.004,
    doorway: bool = True,
    seed: int = 0,
) -> trimesh.Trimesh:
    """A scan-like room, z up, floor near z = 0 (see the section comment).

    ceiling: "none", "partial" (over the 40 % of the room at small x) or "full" (holed);
    furniture_kind: "living", "bedroom", "sparse" or "none"; floor_holes: fraction of 0.2 m floor
    cells missing at random (the floor under furniture is always missing); missing_wall: the
    fraction of the wall x = 0 not scanned (from the top); floor_noise: the floor's vertex noise
    (m; a dark carpet seen by a phone's depth sensor is noisier than the walls); doorway: an open
    doorway (else the door is closed, flush with the wall).
    """
    rng = np.random.default_rng(seed)
    sx, sy, h = size[0], size[1], height
    cell = 0.2
    u, v = (
        np.linspace(0, sx, int(round(sx / cell)) + 1),
        np.linspace(0, sy, int(round(sy / cell)) + 1),
    )
    cu, cv = np.meshgrid((u[:-1] + u[1:]) / 2, (v[:-1] + v[1:]) / 2)
    keep = rng.random(cu.shape) >= floor_holes
    parts: list = []
    if furniture_kind != "none":
        meshes, feet = _furnish(sx, sy, furniture_kind, rng)
        parts += meshes
        for x0, y0, x1, y1 in feet:
            keep &= ~((cu > x0) & (cu < x1) & (cv > y0) & (cv < y1))

    def floor_point(x, y):
        z = 0.012 * np.sin(1.3 * x) * np.cos(0.9 * y) + 0.006 * np.sin(5.0 * x + 2.0 * y)
        return np.stack([x, y, z], 1)

    parts.append(_sheet(u, v, keep, floor_point, rng, floor_noise))
    if ceiling != "none":
        top = rng.random(cu.shape) >= (floor_holes if ceiling == "full" else 0.1)
        if ceiling == "partial":
            top &= cu < 0.4 * sx
        parts.append(
            _sheet(v, u, top.T, lambda y, x: np.stack([x, y, np.full_like(x, h)], 1), rng, 0.006)
        )
    for wall in _thick_walls(sx, sy, h, wall_thickness, missing_wall, doorway):
        parts.append(wall.subdivide_to_size(0.3, max_iter=8))
    mesh = trimesh.util.concatenate(parts)
    verts = np.asarray(mesh.vertices) + rng.normal(0.0, 0.005, mesh.vertices.shape)
    faces = np.asarray(mesh.faces).copy()
    flip = rng.random(len(faces)) < 0.3
    faces[flip] = faces[flip][:, ::-1]
    return trimesh.Trimesh(verts, faces, process=False)


SCAN_LIKE: dict[str, dict] = {
    # a phone-app scan of a small furnished bedroom: holed ceiling, noisy carpet, door closed
    "phone bedroom": dict(
        size=(4.2, 3.6),
        height=2.5,
        ceiling="full",
        furniture_kind="bedroom",
        floor_noise=0.02,
        doorway=False,
    ),
    # a living-room reconstruction: no ceiling, 0.3 m walls, much clutter
    "living room": dict(size=(7.0, 5.0), height=2.7, wall_thickness=0.3, seed=1),
    # a hall much longer than wide, its long walls (12 x 3.2 m) bigger than the floor (12 x 3 m)
    "long hall": dict(size=(12.0, 3.0), height=3.2, ceiling="partial", seed=2),
    # a narrow study lined with bookcases: each long wall has 1.3 x the floor's area
    "narrow study": dict(size=(2.0, 5.0), height=2.6, ceiling="partial", furniture_kind="study"),
    # the same study with its door shut: its desk wall could be the floor, nothing says not
    "narrow study, door shut": dict(
        size=(2.0, 5.0), height=2.6, ceiling="partial", furniture_kind="study", doorway=False
    ),
    # a corridor, 10 x 2 m, half a ceiling, things along both walls
    "corridor": dict(
        size=(10.0, 2.0), height=2.6, ceiling="partial", furniture_kind="corridor", seed=3
    ),
    # the same corridor with its things along one wall only: that wall could be the floor
    "one-sided corridor": dict(
        size=(10.0, 2.0), height=2.6, ceiling="partial", furniture_kind="sparse", seed=3
    ),
    # an empty room closed on all six sides, door shut: nothing says which side is the floor
    "closed empty room": dict(
        size=(8.0, 3.0),
        height=2.8,
        ceiling="full",
        furniture_kind="none",
        floor_holes=0.0,
        doorway=False,
        seed=4,
    ),
}
