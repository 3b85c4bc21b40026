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
