"""Compiled scene + robot models cached on disk, so a cached scene is ready at once.

Compiling a large scan with the G1 takes seconds (1.7 s for 1M triangles); MuJoCo can save a
compiled model (``mujoco.mj_saveModel``, a ``.mjb``) and load it back
(``mujoco.MjModel.from_binary_path``) in a fraction of that. :func:`cached_model` returns the
model ``build()`` would compile, from the cache (namespace ``model``) when an entry exists for the
same key, else by calling ``build()`` and writing the entry atomically
(:mod:`traj_vln_mj.scene.cache`). The key holds everything the compiled model depends on:

- the scene (:meth:`~traj_vln_mj.scene.loader.Scene.model_key`: the mesh file's content hash and
  import options, the storey's floor height, the floor plane, the scene name),
- the robot MJCF's bytes and the bytes of every file it names (meshes, textures, includes),
- the camera mounts (body, pose, intrinsics, depth range),
- the plant kind (``variant``), MuJoCo's version, and the source of the modules that build the
  model (scene/spec_build.py, world.py, robot/model.py, robot/mounts.py).

An unreadable entry is dropped and rebuilt. Scenes without a content key (hand-made objects)
are compiled every time.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path

import mujoco

from traj_vln_mj.atomic import jsonable
from traj_vln_mj.robot import DEFAULT_ROBOT_XML
from traj_vln_mj.scene import cache as cache_mod

NAMESPACE = "model"
MODEL_FILE = "model.mjb"
_CODE_MODULES = ("scene/spec_build.py", "world.py", "robot/model.py", "robot/mounts.py")


def _package_root() -> Path:
    return Path(__file__).resolve().parents[1]


def robot_files(robot_xml: str | Path | None) -> list[Path]:
    """The robot MJCF and the files it names (``file="..."``, resolved against its meshdir /
    texturedir / its folder), existing ones only, in a stable order."""

    path = Path(robot_xml) if robot_xml is not None else DEFAULT_ROBOT_XML
    path = path.resolve()
    out = [path]
    try:
        text = path.read_text(errors="ignore")
    except OSError:
        return out
    dirs = [path.parent]
    for attr in ("meshdir", "texturedir", "assetdir"):
        for d in re.findall(rf'{attr}="([^"]+)"', text):
            dirs.append((path.parent / d).resolve())
    for name in sorted(set(re.findall(r'\bfile="([^"]+)"', text))):
        for d in dirs:
            if (d / name).is_file():
                out.append((d / name).resolve())
                break
    return out


def mounts_text(mounts: Mapping) -> str:
    """Stable JSON of camera mounts (everything but the file they were read from)."""

    rows = {}
    for name, m in sorted(mounts.items()):
        d = jsonable(m)
        d.pop("source", None)
        rows[name] = d
    return json.dumps(rows, sort_keys=True)


def model_cache_key(
    scene_key: str, mounts: Mapping, robot_xml: str | Path | None, variant: str
) -> str:
    """The cache key of a compiled scene + robot model (see the module docstring)."""
    root = _package_root()
    extra = json.dumps([scene_key, mounts_text(mounts), variant, mujoco.__version__])
    code = [root / m for m in _CODE_MODULES if (root / m).is_file()]
    return cache_mod.hash_files([*robot_files(robot_xml), *code], extra=extra)


def cached_model(
    scene,
    mounts: Mapping,
    build: Callable[[], mujoco.MjModel],
    *,
    robot_xml: str | Path | None = None,
    variant: str = "kinematic",
    cache_dir: str | Path | None = None,
) -> mujoco.MjModel:
    """The compiled model of ``scene`` with the robot: cached, or ``build()`` (then cached).

    ``build`` must compile exactly what the key describes (the scene's spec with the robot,
    ``mounts`` and ``robot_xml``, for plant ``variant``). ``cache_dir`` defaults to the scene's
    (``load_scene(cache_dir=...)``), else :func:`traj_vln_mj.scene.cache.cache_root`.
    """
    scene_key = scene.model_key() if hasattr(scene, "model_key") else None
    if scene_key is None:
        return build()
    root = cache_mod.cache_root(cache_dir if cache_dir is not None else scene.cache_dir)
    key = model_cache_key(scene_key, mounts, robot_xml, variant)
    entry = cache_mod.lookup(root, NAMESPACE, key)
    if entry is not None:
        try:
            return mujoco.MjModel.from_binary_path(str(entry / MODEL_FILE))
        except Exception:  # noqa: BLE001  MuJoCo raises ValueError/RuntimeError for bad files
            shutil.rmtree(entry, ignore_errors=True)  # corrupt: drop it, compile below
    model = build()
    cache_mod.write_entry(
        root, NAMESPACE, key, lambda d: mujoco.mj_saveModel(model, str(d / MODEL_FILE), None)
    )
    return model
