"""Import scene meshes (GLB/glTF, OBJ+MTL, PLY, STL) with trimesh into world-frame mesh parts.

Output frame: world, z up, metres. ``world = R_up @ (scale * p_file) + origin`` where ``R_up`` maps
the file's up axis to +z (glTF is y-up by specification: ``(x, y, z)_file -> (x, -z, y)_world``).
Node transforms of glTF/GLB scene graphs are applied before the up-axis rotation. With
``up_axis="auto"`` (the default) the axis is detected from the geometry
(:mod:`traj_vln_mj.scene.up_axis`; glTF keeps +y unless the geometry confidently says otherwise,
an OBJ/PLY/STL whose geometry is ambiguous is refused with ``AmbiguousUpAxisError``);
the choice, its confidence, the floor size and any warnings are in :attr:`ImportedMesh.placement`.
A texture a material names but that is missing or unreadable gives a warning naming the file.

Geometry is split by material into :class:`MeshPart` s, each with at most ``chunk_faces`` triangles
(MuJoCo meshes are kept moderate so compilation and per-mesh buffers stay small). Textures are
resized to at most ``max_texture`` pixels per side (rendering speed under llvmpipe).

Vertex colours (PLY scans): MuJoCo has no per-vertex colour, so they are BAKED INTO A PALETTE
TEXTURE: each face gets the mean colour of its vertices quantised to 4 bits per channel; each
palette colour is a 4x4 texel block (so the first mip levels stay exact) and the face's UVs point
at the centre of its block. Colour is therefore flat per triangle, which is fine for dense scans.

Results are cached (content hash of the file and the files it references, plus the options) under
``<cache>/mesh/<key>/`` with atomic writes, see :mod:`traj_vln_mj.scene.cache`.
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.image_io import atomic_write_png, encode_png
from traj_vln_mj.scene import cache as cache_mod
from traj_vln_mj.scene import up_axis as up_axis_mod
from traj_vln_mj.scene.errors import (
    EmptyMeshError,
    NonFiniteMeshError,
    SceneFileNotFoundError,
    UnsupportedFormatError,
)
from traj_vln_mj.scene.up_axis import (
    UP_AXES,
    Placement,
    UpAxisChoice,
)
from traj_vln_mj.scene.walkable import floor_triangles

SUPPORTED_FORMATS: tuple[str, ...] = (".glb", ".gltf", ".obj", ".ply", ".stl")
FORMAT_UP_AXIS: dict[str, str] = {".glb": "y", ".gltf": "y"}  # glTF: y-up by specification
IMPORTER_VERSION = "6"
MIN_STOREY_HEIGHT_M = 1.8


class SceneWarning(UserWarning):
    """A scene loads but something is probably wrong (up axis unclear, scale, missing texture)."""


@dataclass(frozen=True)
class ImportOptions:
    """How to place a mesh file in the world.

    up_axis: the file's up axis, or "auto" (also None): detected from the geometry.
    scale: metres per file unit. origin: world position (m) of the file origin (after rotation).
    floor_to_zero: shift z so the detected floor lies at z = 0.
    chunk_faces: most triangles per MuJoCo mesh. max_texture: largest texture side (px).
    """

    up_axis: UpAxisChoice | None = "auto"
    scale: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor_to_zero: bool = False
    chunk_faces: int = 200_000
    max_texture: int = 512

    def key(self, suffix: str) -> str:
        """Stable text of the options that affect the result (part of the cache key)."""
        return json.dumps(
            [
                IMPORTER_VERSION,
                self.up_axis or "auto",
                suffix,
                float(self.scale),
                [float(o) for o in self.origin],
                self.floor_to_zero,
                self.chunk_faces,
                self.max_texture,
            ]
        )


@dataclass(frozen=True, eq=False)
class MeshPart:
    """One MuJoCo-ready mesh: world-frame (z up, m) vertices, faces, optional UVs and texture.

    texcoords follow MuJoCo's convention: (u, v) with v = 0 at the FIRST image row.
    texture: uint8 (H, W, 3) or None; rgba multiplies the texture colour.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    texcoords: np.ndarray | None
    rgba: tuple[float, float, float, float]
    texture: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class ImportedMesh:
    """All parts of an imported mesh file plus bookkeeping.

    floor_z: detected floor height (world m) after any shift (0 when floor_to_zero).
    key: cache key; from_cache: whether this result was read from the cache.
    placement: the up axis used and why, the floor size, warnings (see
    :class:`traj_vln_mj.scene.up_axis.Placement`). storeys: world z (m) of each storey's floor,
    lowest first (``storeys[0] == floor_z``), see :func:`storey_levels`.
    """

    source: Path
    parts: tuple[MeshPart, ...]
    floor_z: float
    key: str
    from_cache: bool
    placement: Placement = Placement("z", "given")
    storeys: tuple[float, ...] = ()

    @property
    def n_faces(self) -> int:
        """Total triangle count."""
        return int(sum(len(p.faces) for p in self.parts))

    def bounds(self) -> np.ndarray:
        """(2, 3) world AABB [min, max] in metres."""
        lo = np.min([p.vertices.min(0) for p in self.parts], axis=0)
        hi = np.max([p.vertices.max(0) for p in self.parts], axis=0)
        return np.stack([lo, hi]).astype(float)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float32 world triangles of all parts."""
        return np.concatenate([p.vertices[p.faces] for p in self.parts])


def up_rotation(up_axis: str) -> np.ndarray:
    """3x3 rotation world_R_file taking the file's ``up_axis`` to world +z (right-handed)."""
    mats = {
        "z": np.eye(3),
        "y": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float),  # (x,y,z) -> (x,-z,y)
        "x": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float),
        "-z": np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], float),
        "-y": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float),
        "-x": np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
    }
    if up_axis not in mats:
        raise ConfigError(f"up_axis {up_axis!r} invalid; valid: {', '.join(UP_AXES)}")
    return mats[up_axis]


def referenced_files(path: Path) -> list[Path]:
    """Files a mesh file refers to (OBJ: mtllib + texture maps; glTF: buffers/images), existing."""
    out: list[Path] = []
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            text = path.read_text(errors="ignore")
            for mtl in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
                mp = path.parent / mtl
                if mp.is_file():
                    out.append(mp)
                    mtext = mp.read_text(errors="ignore")
                    for tex in re.findall(
                        r"^\s*map_\w+\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtext, flags=re.M
                    ):
                        tp = mp.parent / tex
                        if tp.is_file():
                            out.append(tp)
        elif suffix == ".gltf":
            doc = json.loads(path.read_text())
            for item in doc.get("buffers", []) + doc.get("images", []):
                uri = item.get("uri", "")
                if uri and not uri.startswith("data:") and (path.parent / uri).is_file():
                    out.append(path.parent / uri)
    except (OSError, ValueError):
        pass
    return sorted(set(out))


def _image_problem(data_or_path: bytes | Path) -> str | None:
    """Why an image cannot be decoded (missing / unreadable), or None if it can."""
    try:
        if isinstance(data_or_path, Path):
            if not data_or_path.is_file():
                return "not found"
            with Image.open(data_or_path) as img:
                img.load()
        else:
            with Image.open(io.BytesIO(data_or_path)) as img:
                img.load()
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        return f"unreadable ({type(exc).__name__})"
    return None


def _gltf_document(path: Path) -> tuple[dict, bytes]:
    """(JSON document, binary chunk or b"") of a .gltf / .glb file."""
    raw = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        return json.loads(raw.decode("utf-8")), b""
    if raw[:4] != b"glTF":
        raise UnsupportedFormatError(f"{path}: not a GLB file (no glTF header)")
    doc, binary, off = None, b"", 12
    while off + 8 <= len(raw):
        length = int.from_bytes(raw[off : off + 4], "little")
        kind = raw[off + 4 : off + 8]
        chunk = raw[off + 8 : off + 8 + length]
        if kind == b"JSON":
            doc = json.loads(chunk.decode("utf-8"))
        elif kind == b"BIN\0":
            binary = chunk
        off += 8 + length
    if doc is None:
        raise UnsupportedFormatError(f"{path}: a GLB file without a JSON chunk")
    return doc, binary


def texture_problems(path: Path) -> list[str]:
    """One line per texture a material names that is missing or cannot be decoded.

    OBJ: ``mtllib`` files and every ``map_*`` of their materials; glTF/GLB: every image a
    material's texture uses (external files, data URIs and images embedded in the GLB).
    """
    out: list[str] = []
    suffix = path.suffix.lower()
    try:
        if suffix == ".obj":
            text = path.read_text(errors="ignore")
            for mtl in re.findall(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
                mp = path.parent / mtl
                if not mp.is_file():
                    out.append(f"{path}: material library {mtl} not found ({mp}); untextured")
                    continue
                mtext = mp.read_text(errors="ignore")
                for tex in re.findall(
                    r"^\s*map_\w+\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", mtext, flags=re.M
                ):
                    why = _image_problem(mp.parent / tex)
                    if why:
                        out.append(
                            f"{path}: texture {tex} named by {mp.name} is {why} "
                            f"({mp.parent / tex}); those surfaces are untextured"
                        )
        elif suffix in (".gltf", ".glb"):
            import base64

            doc, binary = _gltf_document(path)
            used = {
                t.get("source")
                for t in doc.get("textures", [])
                if isinstance(t, dict) and t.get("source") is not None
            }
            views = doc.get("bufferViews", [])
            for i, img in enumerate(doc.get("images", [])):
                if i not in used:
                    continue
                label = img.get("name") or img.get("uri", "")[:40] or f"image #{i}"
                uri = img.get("uri")
                if uri and uri.startswith("data:"):
                    try:
                        why = _image_problem(base64.b64decode(uri.split(",", 1)[1]))
                    except (ValueError, IndexError):
                        why = "unreadable (bad data URI)"
                elif uri:
                    why = _image_problem(path.parent / uri)
                else:
                    bv = img.get("bufferView")
                    v = views[bv] if bv is not None else {}
                    start = int(v.get("byteOffset", 0))
                    data = binary[start : start + int(v.get("byteLength", 0))]
                    why = _image_problem(data) if data else "missing from the file"
                    label = f"embedded {label}"
                if why:
                    out.append(f"{path}: texture {label} is {why}; those surfaces are untextured")
    except (OSError, ValueError, KeyError, IndexError, TypeError, UnicodeDecodeError) as exc:
        out.append(f"{path}: could not check its textures ({type(exc).__name__}: {exc})")
    return out


def check_mesh_path(path: str | os.PathLike) -> Path:
    """Validate that ``path`` exists and has a supported suffix; return it as a Path."""
    p = Path(path)
    if not p.is_file():
        raise SceneFileNotFoundError(
            f"mesh file not found: {p}; give an existing path to a "
            f"{'/'.join(SUPPORTED_FORMATS)} file"
        )
    if p.suffix.lower() not in SUPPORTED_FORMATS:
        raise UnsupportedFormatError(
            f"unsupported mesh format {p.suffix!r} for {p}; "
            f"supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return p


# ----------------------------------------------------------------------------- materials


def _to_rgb_array(image: Image.Image, max_side: int) -> np.ndarray:
    """PIL image -> uint8 (H, W, 3), downsized so the longer side is <= max_side."""
    img = image.convert("RGB")
    if max(img.size) > max_side:
        s = max_side / max(img.size)
        img = img.resize(
            (max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s))),
            Image.Resampling.LANCZOS,
        )
    return np.asarray(img, dtype=np.uint8).copy()


def _material_of(visual: object, max_side: int) -> tuple[tuple[float, ...], np.ndarray | None]:
    """(rgba in [0,1], texture or None) of a trimesh TextureVisuals material."""
    mat = getattr(visual, "material", None)
    rgba = (1.0, 1.0, 1.0, 1.0)
    image = None
    if mat is None:
        return rgba, None
    if isinstance(mat, trimesh.visual.material.PBRMaterial):
        if mat.baseColorFactor is not None:
            rgba = tuple(float(c) / 255.0 for c in np.asarray(mat.baseColorFactor, float)[:4])
        image = mat.baseColorTexture
    else:
        diffuse = getattr(mat, "diffuse", None)
        if diffuse is not None:
            rgba = tuple(float(c) / 255.0 for c in np.asarray(diffuse, float)[:4])
        image = getattr(mat, "image", None)
    tex = _to_rgb_array(image, max_side) if isinstance(image, Image.Image) else None
    if tex is not None and len(rgba) == 4 and rgba[3] == 0:
        rgba = (rgba[0], rgba[1], rgba[2], 1.0)
    return tuple(rgba), tex  # type: ignore[return-value]


def bake_palette(face_rgb: np.ndarray, block: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Bake per-face colours into a palette texture.

    face_rgb: (F, 3) uint8. Returns (texture uint8 (H, W, 3), face_uv (F, 2) float32) where each
    face's UV is the centre of its colour's ``block`` x ``block`` texel block (MuJoCo UV: v = 0 at
    row 0). Colours are quantised to 4 bits per channel (<= 4096 palette entries, <= 256x256 px).
    """
    q = face_rgb.astype(np.int32) >> 4
    code = (q[:, 0] << 8) | (q[:, 1] << 4) | q[:, 2]
    palette, inverse = np.unique(code, return_inverse=True)
    n = len(palette)
    per_row = 64
    rows = (n + per_row - 1) // per_row
    w, h = per_row * block, rows * block
    colors = np.stack([(palette >> 8) & 15, (palette >> 4) & 15, palette & 15], 1) * 17
    tex = np.zeros((rows, per_row, 3), np.uint8)
    tex.reshape(-1, 3)[:n] = colors.astype(np.uint8)
    tex = np.repeat(np.repeat(tex, block, 0), block, 1)
    col, row = inverse % per_row, inverse // per_row
    uv = np.stack([(col * block + block / 2) / w, (row * block + block / 2) / h], 1)
    return tex, uv.astype(np.float32)


# ----------------------------------------------------------------------------- loading


@dataclass
class _Group:
    rgba: tuple[float, ...]
    texture: np.ndarray | None
    verts: list[np.ndarray] = field(default_factory=list)
    faces: list[np.ndarray] = field(default_factory=list)
    uvs: list[np.ndarray | None] = field(default_factory=list)
    count: int = 0


def _scene_meshes(path: Path) -> list[trimesh.Trimesh]:
    """All triangle meshes of ``path`` with scene-graph (node) transforms applied (file frame)."""
    try:
        loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise EmptyMeshError(
            f"could not read mesh {path}: {exc}; is it a valid {path.suffix} file?"
        ) from exc
    meshes: list[trimesh.Trimesh] = []
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        m = geom.copy()
        m.apply_transform(transform)
        meshes.append(m)
    return meshes


def _visual_key_and_material(mesh: trimesh.Trimesh, max_side: int):
    """(group key, rgba, texture, per-vertex uv or None, baked per-face uv or None)."""
    vis = mesh.visual
    if isinstance(vis, trimesh.visual.TextureVisuals):
        rgba, tex = _material_of(vis, max_side)
        uv = None
        if tex is not None and vis.uv is not None and len(vis.uv) == len(mesh.vertices):
            uv = np.asarray(vis.uv, np.float64)[:, :2].copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # trimesh: v up from the bottom row; MuJoCo: v from row 0
        else:
            tex = None
        key = ("tex", id(vis.material))
        return key, rgba, tex, uv, None
    if isinstance(vis, trimesh.visual.ColorVisuals) and vis.kind in ("vertex", "face"):
        fc = (
            np.asarray(vis.face_colors)[:, :3]
            if vis.kind == "face"
            else np.asarray(vis.vertex_colors)[:, :3][mesh.faces].mean(1)
        )
        fc = np.asarray(fc).astype(np.uint8)
        if np.all(fc == fc[0]):
            rgba = tuple(float(c) / 255 for c in fc[0]) + (1.0,)
            return ("rgb", tuple(fc[0])), rgba, None, None, None
        return ("baked", id(mesh)), (1.0, 1.0, 1.0, 1.0), None, None, fc
    color = (0.7, 0.7, 0.7, 1.0)
    return ("default",), color, None, None, None


def _read_parts(
    path: Path, opts: ImportOptions
) -> tuple[list[MeshPart], float, Placement, tuple[float, ...]]:
    """Load, place, group by material, chunk. Returns (parts, floor_z, placement, storeys)."""
    meshes = _scene_meshes(path)
    if not meshes:
        raise EmptyMeshError(
            f"mesh file {path} contains no triangles (point cloud or empty "
            "scene?); export the scan as a triangle mesh"
        )
    for m in meshes:
        if not np.all(np.isfinite(m.vertices)):
            bad = int((~np.isfinite(np.asarray(m.vertices))).any(1).sum())
            raise NonFiniteMeshError(
                f"mesh {path} has {bad} vertices with NaN/inf coordinates; "
                "repair or re-export the mesh"
            )
    file_tris = None
    if opts.up_axis in (None, "auto"):
        file_tris = np.concatenate([np.asarray(m.vertices, np.float32)[m.faces] for m in meshes])
    up, why, detection, notes = up_axis_mod.place(
        file_tris, opts.up_axis, FORMAT_UP_AXIS.get(path.suffix.lower()), str(path)
    )
    rot = up_rotation(up) * float(opts.scale)
    origin = np.asarray(opts.origin, float)
    groups: dict[tuple, _Group] = {}
    for m in meshes:
        v = np.asarray(m.vertices, np.float64)
        key, rgba, tex, uv, baked = _visual_key_and_material(m, opts.max_texture)
        f = np.asarray(m.faces, np.int64)
        if baked is not None:  # unweld: 3 vertices per face, UV at the face's palette texel
            tex, fuv = bake_palette(baked)
            v = v[f].reshape(-1, 3)
            uv = np.repeat(fuv, 3, axis=0).astype(np.float64)
            f = np.arange(len(v)).reshape(-1, 3)
        g = groups.setdefault(key, _Group(rgba=rgba, texture=tex))
        g.verts.append(v @ rot.T + origin)
        g.faces.append(f + g.count)
        g.uvs.append(uv)
        g.count += len(v)
    parts: list[MeshPart] = []
    for gi, g in enumerate(groups.values()):
        verts = np.concatenate(g.verts).astype(np.float32)
        faces = np.concatenate(g.faces)
        has_uv = g.texture is not None and all(u is not None for u in g.uvs)
        uvs = np.concatenate(g.uvs).astype(np.float32) if has_uv else None
        parts.extend(
            _chunk(
                f"part{gi}",
                verts,
                faces,
                uvs,
                g.rgba,
                g.texture if has_uv else None,
                opts.chunk_faces,
            )
        )
    world_tris = np.concatenate([p.vertices[p.faces] for p in parts])
    floor_z = estimate_floor_z(world_tris)
    levels = storey_levels(world_tris, floor_z)
    extent_z = float(np.ptp(world_tris[..., 2]))
    sample = world_tris[up_axis_mod.sample_faces(len(world_tris))]
    ftris = floor_triangles(sample, floor_z, max(0.04, 0.005 * extent_z))
    scale_check = up_axis_mod.check_scale(ftris[..., :2] if len(ftris) else world_tris[..., :2])
    if not scale_check.plausible:
        new = float(opts.scale) * float(scale_check.suggested_scale)
        notes.append(
            f"{path}: the floor is {scale_check.floor_across_m:.3g} m across at scale "
            f"{opts.scale:g}, implausible for a room; if the file is in other units use scale "
            f"{new:g} (--scale {new:g}, or scale = {new:g} in scene.toml [mesh])"
        )
    notes += texture_problems(path)
    placement = Placement(
        up_axis=up,
        source=why,
        scale=float(opts.scale),
        detection=detection,
        floor_across_m=scale_check.floor_across_m,
        suggested_scale=scale_check.suggested_scale,
        warnings=tuple(notes),
    )
    if opts.floor_to_zero:
        shift = np.array([0.0, 0.0, -floor_z], np.float32)
        parts = [
            MeshPart(p.name, p.vertices + shift, p.faces, p.texcoords, p.rgba, p.texture)
            for p in parts
        ]
        levels = tuple(z - floor_z for z in levels)
        floor_z = 0.0
    return parts, float(floor_z), placement, tuple(float(z) for z in levels)


def _chunk(
    name: str,
    verts: np.ndarray,
    faces: np.ndarray,
    uvs: np.ndarray | None,
    rgba: tuple,
    tex: np.ndarray | None,
    chunk_faces: int,
) -> list[MeshPart]:
    """Split one material group into parts of at most ``chunk_faces`` faces (reindexed)."""
    out = []
    for ci, start in enumerate(range(0, len(faces), chunk_faces)):
        f = faces[start : start + chunk_faces]
        used, inv = np.unique(f.ravel(), return_inverse=True)
        out.append(
            MeshPart(
                name=f"{name}_{ci}",
                vertices=np.ascontiguousarray(verts[used]),
                faces=inv.reshape(-1, 3).astype(np.int32),
                texcoords=None if uvs is None else np.ascontiguousarray(uvs[used]),
                rgba=tuple(float(c) for c in rgba),  # type: ignore[arg-type]
                texture=tex,
            )
        )
    return out


def _normals(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(triangles, unnormalised normals, their norms = 2 x area); float32 input stays float32."""
    tri = np.asarray(triangles)
    if tri.dtype not in (np.float32, np.float64):
        tri = tri.astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return tri, n, np.linalg.norm(n, axis=1)


def estimate_floor_z(triangles: np.ndarray, bin_m: float = 0.02) -> float:
    """Floor height (m): area-weighted median z of the lowest up-facing bin with >= 25 % of the max.

    triangles: (F, 3, 3) world (z up). Falls back to the minimum z if nothing faces up.
    """
    tri, n, area2 = _normals(triangles)
    up = (n[:, 2] > 0.9 * area2) & (area2 > 0)
    if not np.any(up):
        return float(tri[..., 2].min())
    z = tri[up, :, 2].mean(1)
    w = area2[up]
    lo = z.min()
    idx = np.floor((z - lo) / bin_m).astype(np.int64)
    hist = np.bincount(idx, weights=w)
    first = int(np.nonzero(hist >= 0.25 * hist.max())[0][0])
    sel = idx == first
    zs, ws = z[sel], w[sel]
    order = np.argsort(zs)
    cum = np.cumsum(ws[order])
    return float(zs[order][np.searchsorted(cum, 0.5 * cum[-1])])  # area-weighted median


def storey_levels(
    triangles: np.ndarray, floor_z: float, bin_m: float = 0.02, min_height: float = 1.0
) -> tuple[float, ...]:
    """World z (m) of each storey's floor, lowest (``floor_z``) first.

    A storey floor above ``floor_z`` is an up-facing level (a 2 cm bin holding >= 25 % of the
    largest bin's up-facing area, as for :func:`estimate_floor_z`) at least
    :data:`MIN_STOREY_HEIGHT_M` above the previous storey, with something standing on it: at
    least ``min_height`` m^2 of vertical faces between 0.3 and 1.5 m above it (so a roof or a
    ceiling is not a storey). triangles: (F, 3, 3) world, z up.
    """
    tri, n, area2 = _normals(triangles)
    up = (n[:, 2] > 0.9 * area2) & (area2 > 0)
    vertical = (np.abs(n[:, 2]) < 0.3 * area2) & (area2 > 0)
    levels = [float(floor_z)]
    if not np.any(up):
        return tuple(levels)
    z = tri[up, :, 2].mean(1)
    w = area2[up]
    lo = z.min()
    idx = np.floor((z - lo) / bin_m).astype(np.int64)
    hist = np.bincount(idx, weights=w)
    vz, va = tri[vertical, :, 2].mean(1), 0.5 * area2[vertical]
    for b in np.nonzero(hist >= 0.25 * hist.max())[0]:
        sel = idx == b
        level = float(np.median(z[sel]))
        if level < levels[-1] + MIN_STOREY_HEIGHT_M:
            continue
        standing = va[(vz > level + 0.3) & (vz < level + 1.5)].sum()
        if standing >= min_height:
            levels.append(level)
    return tuple(levels)


# ----------------------------------------------------------------------------- cache I/O


def _save_parts(
    dirpath: Path,
    parts: Sequence[MeshPart],
    floor_z: float,
    placement: Placement,
    storeys: tuple[float, ...],
) -> None:
    """Write parts into an (uncommitted, temporary) cache entry directory."""
    arrays: dict[str, np.ndarray] = {}
    manifest = {
        "floor_z": floor_z,
        "placement": placement.as_dict(),
        "storeys": list(storeys),
        "parts": [],
    }
    tex_names: dict[int, str] = {}
    for i, p in enumerate(parts):
        arrays[f"v{i}"] = p.vertices
        arrays[f"f{i}"] = p.faces
        if p.texcoords is not None:
            arrays[f"t{i}"] = p.texcoords
        tex_file = None
        if p.texture is not None:
            if id(p.texture) not in tex_names:
                tex_names[id(p.texture)] = f"tex{len(tex_names)}.png"
                atomic_write_png(dirpath / tex_names[id(p.texture)], p.texture)
            tex_file = tex_names[id(p.texture)]
        manifest["parts"].append(
            {
                "name": p.name,
                "rgba": list(p.rgba),
                "texture": tex_file,
                "uv": p.texcoords is not None,
            }
        )
    with open(dirpath / "parts.npy.npz", "wb") as f:
        np.savez(f, **arrays)
    (dirpath / "manifest.json").write_text(json.dumps(manifest))


def _load_parts(dirpath: Path) -> tuple[list[MeshPart], float, Placement, tuple[float, ...]]:
    """Read parts from a complete cache entry directory."""
    manifest = json.loads((dirpath / "manifest.json").read_text())
    data = np.load(dirpath / "parts.npy.npz")
    textures: dict[str, np.ndarray] = {}
    parts = []
    for i, m in enumerate(manifest["parts"]):
        tex = None
        if m["texture"]:
            if m["texture"] not in textures:
                img = Image.open(dirpath / m["texture"]).convert("RGB")
                textures[m["texture"]] = np.asarray(img)
            tex = textures[m["texture"]]
        parts.append(
            MeshPart(
                m["name"],
                data[f"v{i}"],
                data[f"f{i}"],
                data[f"t{i}"] if m["uv"] else None,
                tuple(m["rgba"]),
                tex,
            )
        )
    placement = Placement.from_dict(manifest["placement"])
    return parts, float(manifest["floor_z"]), placement, tuple(manifest["storeys"])


def import_mesh(
    path: str | os.PathLike,
    options: ImportOptions | None = None,
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
) -> ImportedMesh:
    """Import a mesh file into world-frame :class:`MeshPart` s (z up, metres), using the cache.

    Raises SceneFileNotFoundError, UnsupportedFormatError, EmptyMeshError, NonFiniteMeshError,
    AmbiguousUpAxisError (OBJ/PLY/STL with ``up_axis="auto"`` whose geometry does not say which
    way is up; nothing is cached then).
    Each call (cached or not) warns (:class:`SceneWarning`) with the placement's warnings.
    """
    p = check_mesh_path(path)
    opts = options or ImportOptions()
    key = cache_mod.hash_files([p, *referenced_files(p)], extra=opts.key(p.suffix.lower()))
    root = cache_mod.cache_root(cache_dir)
    if use_cache:
        entry = cache_mod.lookup(root, "mesh", key)
        if entry is not None:
            try:
                loaded = _load_parts(entry)
            except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile):
                shutil.rmtree(entry, ignore_errors=True)  # unreadable entry: drop it, rebuild
            else:
                parts, floor_z, placement, storeys = loaded
                return _warned(
                    ImportedMesh(p, tuple(parts), floor_z, key, True, placement, storeys)
                )
    parts, floor_z, placement, storeys = _read_parts(p, opts)
    if use_cache:
        cache_mod.write_entry(
            root, "mesh", key, lambda d: _save_parts(d, parts, floor_z, placement, storeys)
        )
    return _warned(ImportedMesh(p, tuple(parts), floor_z, key, False, placement, storeys))


def _warned(mesh: ImportedMesh) -> ImportedMesh:
    for line in mesh.placement.warnings:
        warnings.warn(line, SceneWarning, stacklevel=3)
    return mesh


def texture_png_bytes(texture: np.ndarray) -> bytes:
    """PNG encoding of an (H, W, 3) uint8 texture (for exporting/debugging)."""
    return encode_png(texture)
