"""``load_scene``: a shipped scene name, a scene folder / scene.toml, or a bare mesh -> Scene.

Procedural layouts are generated to a GLB in the cache and imported through the SAME path as an
external scan (:func:`traj_vln_mj.scene.mesh_import.import_mesh`).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.scene import cache as cache_mod
from traj_vln_mj.scene import walkable as walkable_mod
from traj_vln_mj.scene.config import MeshSource, SceneConfig, load_config
from traj_vln_mj.scene.episodes import Episode, load_episodes, scene_matches, validate_episode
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
from traj_vln_mj.scene.up_axis import Placement
from traj_vln_mj.scene.walkable import (
    WalkableGrid,
    WalkableParams,
    build_walkable,
    rasterize_triangles,
)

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
    """A loaded scene (world z up, metres), on one storey.

    ``make_spec()`` returns a FRESH ``mujoco.MjSpec`` (visual-only scene meshes, a collision floor
    plane named ``floor``, lights); ``spec`` is an alias. The walkable grid is the motion
    constraint (see :mod:`traj_vln_mj.scene.walkable`) of storey ``storey`` (floor height
    ``floor_z`` = ``storeys[storey]``); :meth:`on_storey` / :meth:`for_start` give the same scene
    on another storey (grids are built once per storey and shared). ``placement`` says how the
    mesh was placed (up axis, confidence, floor size, warnings).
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
    placement: Placement | None = field(default=None, repr=False)
    storeys: tuple[float, ...] = ()
    storey: int = 0
    walkable_params: WalkableParams = field(default=WalkableParams(), repr=False)
    source: str = ""
    cache_dir: str | None = field(default=None, repr=False)
    _grids: dict = field(default_factory=dict, repr=False)

    def model_key(self) -> str | None:
        """Content key of what :meth:`make_spec` builds (None without an imported mesh)."""
        if self.mesh is None or not getattr(self.mesh, "key", ""):
            return None
        return cache_mod.hash_bytes(
            [
                self.mesh.key.encode(),
                repr((self.name, float(self.floor_z), self.has_floor_mesh)).encode(),
            ]
        )

    def obstacle_cells(self) -> tuple[np.ndarray, tuple[float, float]]:
        """The cells of this storey's walkable grid blocked by geometry, before inflation, and the
        robot's height band.

        Recomputed from the mesh's triangles exactly as :func:`~traj_vln_mj.scene.walkable.
        build_walkable` rasterises them (the grid keeps only the inflated free mask), with the
        parameters the grid was built with (``walkable_params``) and the storey's floor height.
        Returns ``(blocked (H, W) bool, (z_low, z_high) world m)``.
        """
        grid = self.walkable
        params = self.walkable_params
        floor_z = float(self.floor_z)
        band = (floor_z + params.height_band[0], floor_z + params.height_band[1])
        blocked = rasterize_triangles(
            self.mesh.triangles(), grid.shape, grid.origin, grid.resolution, z_range=band
        )
        return blocked, band

    def on_storey(self, index: int) -> Scene:
        """This scene on storey ``index`` (0 = lowest): its grid, floor height and start."""
        levels = self.storeys or (self.floor_z,)
        if not 0 <= index < len(levels):
            raise StartPoseError(
                f"{self.name}: storey {index} does not exist; valid: 0..{len(levels) - 1}"
            )
        if index == self.storey:
            return self
        grid = _storey_grid(self, index)
        start = _default_start(grid)
        return dataclasses.replace(
            self, walkable=grid, floor_z=levels[index], storey=index, default_start=start
        )

    def storey_at(self, xyz: Sequence[float]) -> int:
        """Storey of a 3D world point: the highest storey floor at or below z + 0.5 m."""
        levels = self.storeys or (self.floor_z,)
        below = [k for k, z in enumerate(levels) if z <= float(xyz[2]) + 0.5]
        return below[-1] if below else 0

    def storey_where_free(self, xy: Sequence[float]) -> int:
        """This storey if world xy is free on it, else the lowest storey where it is (or this)."""
        levels = self.storeys or (self.floor_z,)
        if len(levels) == 1 or self.walkable.is_free(np.asarray(xy, float)[:2]):
            return self.storey
        for k in range(len(levels)):
            if _storey_grid(self, k).is_free(np.asarray(xy, float)[:2]):
                return k
        return self.storey

    def episode(self, episode_id: str | None) -> Episode | None:
        """The episode ``episode_id`` of this scene (None: none asked); :class:`UnknownNameError`
        listing this scene's episodes if it has no such one."""
        if episode_id is None:
            return None
        by_id = {e.episode_id: e for e in self.episodes}
        if episode_id not in by_id:
            raise UnknownNameError("episode", episode_id, by_id)
        return by_id[episode_id]

    def for_start(self, *, episode: Episode | None = None, pose=None) -> Scene:
        """This scene on the storey an episode starts on.

        ``pose`` (x, y, yaw: a ``--start`` without a height) picks :meth:`storey_where_free`;
        else the ``episode``'s 3D start picks :meth:`storey_at`; else self.
        """
        if pose is not None:
            return self.on_storey(self.storey_where_free(pose[:2]))
        if episode is not None:
            return self.on_storey(self.storey_at(episode.start))
        return self

    def describe(self) -> str:
        """One line for the run's output: up axis and confidence, storey, floor size."""
        levels = self.storeys or (self.floor_z,)
        storey = f"storey {self.storey} of 0..{len(levels) - 1} (floor z {self.floor_z:.2f} m)"
        head = self.placement.describe() if self.placement is not None else "procedural layout"
        return f"scene {self.name}: {head}; {storey}"

    def info(self) -> dict:
        """JSON-ready placement/storey facts (recorded in episode.json)."""
        levels = self.storeys or (self.floor_z,)
        return {
            "placement": None if self.placement is None else self.placement.as_dict(),
            "storey": self.storey,
            "storeys_floor_z": [round(float(z), 4) for z in levels],
            "floor_z": float(self.floor_z),
        }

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
    """A free point of the largest connected free area, far from obstacles (max clearance)."""
    from scipy import ndimage

    clearance = ndimage.distance_transform_edt(grid.largest_component)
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
    storey: int = 0,
) -> Scene:
    """Load a scene: a shipped name, a scene folder, a scene.toml, or a mesh file path.

    up_axis ("auto" detects it, see :mod:`traj_vln_mj.scene.up_axis`) / scale override a bare
    mesh's (or a [mesh] config's) placement; ``episodes`` is an episodes file (ours or VLN-CE
    .json.gz) that replaces the config's; ``walkable`` overrides the grid parameters;
    ``with_episodes=False`` skips episodes; ``storey`` is the storey whose grid is built (0 =
    lowest). Each episode is validated against the grid of the storey it starts on
    (EpisodeError subclasses). Placement warnings are :class:`SceneWarning` s.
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
        opts = ImportOptions(up_axis="y")  # our own GLB: y-up by spec, pinned
        mesh = import_mesh(glb, opts, cache_dir=cache_dir)
        objects += [
            SemanticObject(o.label, o.position, o.extent, o.room, o.color)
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
    params = walkable or config.walkable
    levels = mesh.storeys or (mesh.floor_z,)
    grids: dict[int, WalkableGrid] = {}
    base = Scene(
        name=config.name,
        mesh=mesh,
        walkable=None,  # type: ignore[arg-type]  # filled below
        objects=tuple(objects),
        episodes=(),
        default_start=(0.0, 0.0, 0.0),
        floor_z=levels[0],
        rooms=config.rooms,
        config=config,
        has_floor_mesh=True,
        placement=None if config.procedural is not None else mesh.placement,
        storeys=tuple(levels),
        storey=-1,
        walkable_params=params,
        source=where,
        cache_dir=None if cache_dir is None else str(cache_dir),
        _grids=grids,
    )
    if not 0 <= storey < len(levels):
        raise StartPoseError(
            f"{where}: storey {storey} does not exist; valid: 0..{len(levels) - 1}"
        )
    grid = _storey_grid(base, storey)
    start = (config.start if storey == 0 else None) or _default_start(grid)
    if not grid.is_free(start[:2]):
        raise StartPoseError(
            f"{where} [start]: {start[:2]} is not on free floor (inside "
            f"furniture/walls or off the floor); nearest free point "
            f"{np.round(grid.snap(start[:2]), 2).tolist()}"
        )
    scene = dataclasses.replace(
        base, walkable=grid, default_start=start, floor_z=levels[storey], storey=storey
    )
    ep_path = Path(episodes) if episodes is not None else config.episodes
    if with_episodes and ep_path is not None:
        if len(levels) == 1:
            eps = load_episodes(ep_path, scene)
        else:  # each episode on the grid of its own storey
            eps = load_episodes(ep_path)
            eps = tuple(e for e in eps if scene_matches(e.scene_id, scene.name)) or eps
            for e in eps:
                grid_e = scene.for_start(episode=e).walkable
                validate_episode(e, grid_e, f"{ep_path} episode {e.episode_id!r}")
        scene = dataclasses.replace(scene, episodes=eps)
    return scene


def _storey_grid(scene: Scene, index: int) -> WalkableGrid:
    """The walkable grid of storey ``index`` of ``scene``: built once per process and shared,
    and cached on disk (namespace ``walkable``) keyed by the mesh's content key, the storey
    height, the grid parameters and the grid code (:func:`grid_cache_key`); an unreadable entry
    is rebuilt."""
    grids = scene._grids
    if index in grids:
        return grids[index]
    levels = scene.storeys or (scene.floor_z,)
    level = float(levels[index])
    root = cache_mod.cache_root(scene.cache_dir)
    key = grid_cache_key(scene.mesh.key, level, scene.walkable_params)
    entry = cache_mod.lookup(root, "walkable", key)
    grid = None
    if entry is not None:
        try:
            grid = WalkableGrid.load(entry / "grid.npz")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            shutil.rmtree(entry, ignore_errors=True)  # corrupt: rebuild below
    if grid is None:
        grid = build_walkable(scene.mesh.triangles(), level, scene.walkable_params, scene.source)
        cache_mod.write_entry(root, "walkable", key, lambda d: grid.save(d / "grid.npz"))
    grids[index] = grid
    return grid


def grid_cache_key(mesh_key: str, floor_z: float, params: WalkableParams) -> str:
    """Cache key of a walkable grid: mesh content key, floor height, parameters, grid code."""
    code = Path(walkable_mod.__file__).read_bytes()
    text = repr((mesh_key, round(floor_z, 6), dataclasses.astuple(params)))
    return cache_mod.hash_bytes([text.encode(), code])
