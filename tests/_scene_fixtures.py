"""Small generated mesh fixtures for the scene tests (nothing binary is committed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

YUP_T_ZUP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


def quadrant_texture(size: int = 64) -> np.ndarray:
    """Texture whose top-left quadrant is red, top-right green, bottom half blue (rows 0 = top)."""
    img = np.zeros((size, size, 3), np.uint8)
    h = size // 2
    img[:h, :h] = (255, 0, 0)
    img[:h, h:] = (0, 255, 0)
    img[h:] = (0, 0, 255)
    return img


def room_mesh(
    size: float = 4.0, height: float = 2.5, wall: bool = True, box: bool = True
) -> trimesh.Trimesh:
    """A z-up room: floor quad [0, size]^2 at z = 0, four walls, an optional central box."""
    s, h = size, height
    parts = [trimesh.Trimesh([[0, 0, 0], [s, 0, 0], [s, s, 0], [0, s, 0]], [[0, 1, 2], [0, 2, 3]])]
    if wall:
        for a, b in (((0, 0), (s, 0)), ((s, 0), (s, s)), ((s, s), (0, s)), ((0, s), (0, 0))):
            v = [[*a, 0], [*b, 0], [*b, h], [*a, h]]
            parts.append(trimesh.Trimesh(v, [[0, 2, 1], [0, 3, 2]]))
    if box:
        t = trimesh.transformations.translation_matrix((s / 2, s / 2, 0.4))
        parts.append(trimesh.creation.box((0.6, 0.6, 0.8), t))
    return trimesh.util.concatenate(parts)


def textured(mesh: trimesh.Trimesh, image: np.ndarray) -> trimesh.Trimesh:
    """Copy of mesh with planar UVs (xy / extent) and a PBR material with ``image``."""
    m = mesh.copy()
    v = np.asarray(m.vertices)
    uv = (v[:, :2] - v[:, :2].min(0)) / np.ptp(v[:, :2], axis=0).clip(1e-9)
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(image))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    return m


def write_glb(path: Path, mesh: trimesh.Trimesh, node_offset=(0.0, 0.0, 0.0)) -> Path:
    """GLB (y-up by spec): the z-up mesh under a node transform yup_T_zup @ translate(offset)."""
    sc = trimesh.Scene()
    t = YUP_T_ZUP @ trimesh.transformations.translation_matrix(node_offset)
    sc.add_geometry(mesh, geom_name="room", node_name="room_node", transform=t)
    path.write_bytes(sc.export(file_type="glb"))
    return path


def write_obj(folder: Path, mesh: trimesh.Trimesh) -> Path:
    """OBJ + MTL + PNG (z-up) in ``folder``; returns the .obj path."""
    folder.mkdir(parents=True, exist_ok=True)
    files = trimesh.exchange.obj.export_obj(
        mesh, include_texture=True, return_texture=True, mtl_name="room.mtl"
    )
    text, extra = files
    (folder / "room.obj").write_text(text)
    for name, data in extra.items():
        (folder / name).write_bytes(data)
    return folder / "room.obj"


def write_ply(path: Path, mesh: trimesh.Trimesh, colors: np.ndarray) -> Path:
    """PLY with per-vertex RGBA colours ``colors`` (N, 4) uint8."""
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colors, process=False)
    path.write_bytes(m.export(file_type="ply"))
    return path
