"""``load_scene``: a shipped scene name, a scene folder / scene.toml, or a bare mesh -> Scene.

Procedural layouts are generated to a GLB in the cache and imported through the SAME path as an
external scan (:func:`traj_vln_mj.scene.mesh_import.import_mesh`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.scene.config import MeshSource, SceneConfig, load_config
from traj_vln_mj.scene.episodes import Episode, load_episodes
from traj_vln_mj.scene.errors import (
    SceneFileNotFoundError,
    StartPoseError,
    UnsupportedFormatError,
)
from traj_vln_mj.scene.mesh_import import (
    SUPPORTED_FORMATS,
    ImportedMesh,
    ImportOptions,
    import_mesh,
)
from traj_vln_mj.scene.objects import Room, SemanticObject
from traj_vln_mj.scene.procedural import generate_glb, placed_objects
from traj_vln_mj.scene.spec_build import build_world_spec
from traj_vln_mj.scene.walkable import WalkableGrid, WalkableParams, build_walkable

SCENES_ENV = "TRAJ_VLN_MJ_SCENES"


def scenes_dir() -> Path:
    """Folder of shipped scenes: ``$TRAJ_VLN_MJ_SCENES`` or ``<repo>/scenes``."""
    env = os.environ.get(SCENES_ENV)
    return Path(env) if env else shipped_dir("scenes")


def list_scenes() -> list[str]:
    """Names of the shipped scenes (folders of :func:`scenes_dir` holding a scene.toml)."""
    root = scenes_dir()
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "scene.toml").is_file())


@dataclass(frozen=True, eq=False)
class Scene:
    """A loaded scene (world z up, metres).

    ``make_spec()`` returns a FRESH ``mujoco.MjSpec`` (visual-only scene meshes, a collision floor
    plane named ``floor``, lights); ``spec`` is an alias. The walkable grid is the motion
    constraint (see :mod:`traj_vln_mj.scene.walkable`).
    """

    name: str
    mesh: ImportedMesh = field(repr=False)
    walkable: WalkableGrid = field(repr=False)
    objects: tuple[SemanticObject, ...]
    episodes: tuple[Episode, ...]
    default_start: tuple[float, float, float]
    floor_z: float
    rooms: tuple[Room, ...] = ()
    config: SceneConfig | None = field(default=None, repr=False)
    has_floor_mesh: bool = True

    def make_spec(self) -> mujoco.MjSpec:
        """A new MjSpec of the scene world (each call builds a fresh, independent spec)."""
        return build_world_spec(self.mesh.parts, self.floor_z, self.has_floor_mesh, self.name)

    @property
    def spec(self) -> mujoco.MjSpec:
        """A fresh spec (same as :meth:`make_spec`)."""
        return self.make_spec()

    def room_at(self, xy) -> str | None:
        """Name of the room containing world xy (m), or None."""
        for r in self.rooms:
            if r.contains(xy):
                return r.name
        return None

    def objects_labelled(self, label: str) -> tuple[SemanticObject, ...]:
        """Objects whose label equals ``label``."""
        return tuple(o for o in self.objects if o.label == label)


def _resolve(source: str | os.PathLike) -> tuple[SceneConfig | None, Path | None]:
    """(config, None) for a scene name/folder/toml, (None, mesh path) for a bare mesh."""
    s = str(source)
    p = Path(s)
    if p.suffix.lower() in SUPPORTED_FORMATS:
        return None, p
    if p.suffix.lower() == ".toml" or p.is_dir():
        return load_config(p), None
    if p.suffix:
        if not p.exists():
            raise SceneFileNotFoundError(f"scene source not found: {p}")
        raise UnsupportedFormatError(
            f"cannot load {p}: unsupported format {p.suffix!r}; give a shipped scene name "
            f"({', '.join(list_scenes())}), a scene folder, a scene.toml or a mesh file "
            f"({', '.join(SUPPORTED_FORMATS)})"
        )
    folder = scenes_dir() / s
    if (folder / "scene.toml").is_file():
        return load_config(folder), None
    raise UnknownNameError("scene", s, list_scenes())


def _default_start(grid: WalkableGrid) -> tuple[float, float, float]:
    """A free point far from obstacles (max clearance), yaw 0."""
    from scipy import ndimage

    clearance = ndimage.distance_transform_edt(grid.free)
    ij = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
    xy = grid.cell_to_world(ij)
    return (float(xy[0]), float(xy[1]), 0.0)


def load_scene(
    source: str | os.PathLike,
    *,
    up_axis: str | None = None,
    scale: float | None = None,
    episodes: str | os.PathLike | None = None,
    walkable: WalkableParams | None = None,
    cache_dir: str | os.PathLike | None = None,
    with_episodes: bool = True,
) -> Scene:
    """Load a scene: a shipped name, a scene folder, a scene.toml, or a mesh file path.

    up_axis / scale override a bare mesh's (or a [mesh] config's) placement; ``episodes`` is an
    episodes file (ours or VLN-CE .json.gz) that replaces the config's; ``walkable`` overrides the
    grid parameters; ``with_episodes=False`` skips episodes. Episodes are validated against the
    walkable grid (EpisodeError subclasses).
    """
    config, mesh_path = _resolve(source)
    if config is None:
        assert mesh_path is not None
        config = SceneConfig(
            name=mesh_path.stem,
            folder=mesh_path.parent,
            mesh=MeshSource(mesh_path, ImportOptions(floor_to_zero=True)),
        )
    objects = list(config.objects)
    if config.procedural is not None:
        glb = generate_glb(config.procedural, cache_dir)
        opts = ImportOptions()  # the GLB is y-up by spec; the importer's default handles it
        mesh = import_mesh(glb, opts, cache_dir=cache_dir)
        objects += [
            SemanticObject(o.label, o.position, o.extent, o.room)
            for o in placed_objects(config.procedural)
        ]
    else:
        assert config.mesh is not None
        o = config.mesh.options
        opts = ImportOptions(
            up_axis=up_axis or o.up_axis,
            scale=o.scale if scale is None else scale,
            origin=o.origin,
            floor_to_zero=o.floor_to_zero,
            chunk_faces=o.chunk_faces,
            max_texture=o.max_texture,
        )
        mesh = import_mesh(config.mesh.path, opts, cache_dir=cache_dir)
    where = str(mesh_path) if mesh_path is not None else str(config.folder / "scene.toml")
    grid = build_walkable(mesh.triangles(), mesh.floor_z, walkable or config.walkable, where)
    start = config.start or _default_start(grid)
    if not grid.is_free(start[:2]):
        raise StartPoseError(
            f"{where} [start]: {start[:2]} is not on free floor (inside "
            f"furniture/walls or off the floor); nearest free point "
            f"{np.round(grid.snap(start[:2]), 2).tolist()}"
        )
    scene = Scene(
        name=config.name,
        mesh=mesh,
        walkable=grid,
        objects=tuple(objects),
        episodes=(),
        default_start=start,
        floor_z=mesh.floor_z,
        rooms=config.rooms,
        config=config,
        has_floor_mesh=True,
    )
    ep_path = Path(episodes) if episodes is not None else config.episodes
    if with_episodes and ep_path is not None:
        eps = load_episodes(ep_path, scene)
        scene = Scene(**{**scene.__dict__, "episodes": eps})
    return scene
