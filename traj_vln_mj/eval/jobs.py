"""The job list of an evaluation: which episodes, in which scene, at which waypoints per call.

An EPISODES argument is an episode file (ours, ``.json``, or VLN-CE's, ``.json.gz``) or a shipped
scene name (its own episodes). Each episode becomes one :class:`Job` per ``waypoints_per_call``
value (and, with ``--profile-sweep N``, per response-profile draw ``0 .. N-1``). A job's
identity is its :attr:`Job.key` = ``(scene, episode_id, waypoints_per_call)`` (``+ (profile,)``
in a profile sweep); the results file is keyed by it (resume), and the episode's seed is derived
from the run seed and ``(scene, episode_id)`` alone, so results do not depend on worker count or
order, and the waypoints sweep of one episode sees the same noise at every setting (paired
comparison).

Only episode files are read here (and shipped scenes loaded for their episodes); worlds are built
in the workers.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.scene import list_scenes, load_episodes, load_scene
from traj_vln_mj.scene.episodes import scene_matches

#: Split name of the episodes a shipped scene brings with it (not from an episode file).
SHIPPED_SPLIT = "shipped"
EPISODE_SUFFIXES = (".json", ".json.gz")


@dataclass(frozen=True)
class Job:
    """One episode to run at one ``waypoints_per_call``.

    ``scene`` is the scene's name (the key and the summary use it); ``scene_source`` is what
    :func:`traj_vln_mj.scene.load_scene` is given in the worker (a shipped name or a path).
    ``episode`` is the :class:`traj_vln_mj.scene.Episode` itself (picklable). ``profile``: the
    response-profile draw of a profile sweep (:mod:`traj_vln_mj.control.profile_ranges`), else
    None.
    """

    split: str
    scene: str
    scene_source: str
    episode_id: str
    waypoints_per_call: int
    seed: int
    source: str
    episode: Any
    profile: int | None = None

    @property
    def key(self) -> tuple:
        """The resume key ``(scene, episode_id, waypoints_per_call)`` (``+ (profile,)`` in a
        profile sweep)."""
        base = (self.scene, self.episode_id, self.waypoints_per_call)
        return base if self.profile is None else (*base, self.profile)

    @property
    def job_id(self) -> str:
        """The key as one string, ``scene/episode_id/w<k>`` (``.../p<i>`` in a profile sweep;
        the ``key`` field of a result)."""
        return job_id(self.scene, self.episode_id, self.waypoints_per_call, self.profile)


def job_id(scene: str, episode_id: str, waypoints_per_call: int, profile: int | None = None) -> str:
    """``scene/episode_id/w<k>`` (``/p<i>`` added for profile draw i): a job key as a string."""
    base = f"{scene}/{episode_id}/w{int(waypoints_per_call)}"
    return base if profile is None else f"{base}/p{int(profile)}"


def episode_seed(run_seed: int, scene: str, episode_id: str) -> int:
    """A 31-bit seed from the run seed and the episode's identity (not its position or worker)."""
    digest = hashlib.sha256(f"{int(run_seed)}\x00{scene}\x00{episode_id}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def parse_sweep(text: str | None) -> tuple[int, ...] | None:
    """``"1,2,4,8"`` -> ``(1, 2, 4, 8)`` (sorted, unique); None stays None."""
    if text is None:
        return None
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = sorted({int(p) for p in parts})
    except ValueError:
        raise ConfigError(
            f"--sweep {text!r}: expected comma-separated whole numbers >= 1, e.g. 1,2,4,8"
        ) from None
    if not values or values[0] < 1:
        raise ConfigError(
            f"--sweep {text!r}: expected comma-separated whole numbers >= 1, e.g. 1,2,4,8"
        )
    return tuple(values)


def is_episode_file(arg: str) -> bool:
    """Whether an EPISODES argument names an episode file (by its suffix)."""
    return str(arg).lower().endswith(EPISODE_SUFFIXES)


def split_name(path: str | Path) -> str:
    """The split of an episode file: its name without ``.json`` / ``.json.gz`` (``val_unseen``)."""
    name = Path(path).name
    for suffix in (".json.gz", ".json"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def resolve_scene_id(
    scene_id: str, scene_root: Path | None, shipped: Sequence[str]
) -> tuple[str, str]:
    """An episode's ``scene_id`` -> ``(scene name, load_scene source)``.

    A shipped scene whose name the scene_id names (``plain_room``, ``mp3d/X/X.glb`` -> ``X``) wins;
    else ``scene_root / scene_id`` when that file exists (VLN-CE's ``mp3d/<scan>/<scan>.glb``).
    """

    for name in shipped:
        if scene_matches(scene_id, name):
            return name, name
    if scene_root is not None:
        path = Path(scene_root) / scene_id
        if path.is_file():
            return Path(scene_id).name.split(".")[0], str(path)
    where = f" or a file {Path(scene_root) / scene_id}" if scene_root is not None else ""
    raise ConfigError(
        f"episode scene_id {scene_id!r} names no shipped scene ({', '.join(shipped) or 'none'})"
        f"{where}; give --scene-root DIR holding the scene meshes (VLN-CE: DIR/mp3d/<scan>/"
        "<scan>.glb) or --scene NAME to run every episode of the file in one scene"
    )


def forced_scene_name(scene: str, shipped: Sequence[str]) -> str:
    """The name of a ``--scene`` argument: a shipped name, a folder's / scene.toml's folder name,
    or a mesh file's stem."""
    if scene in shipped:
        return scene
    p = Path(scene)
    if p.suffix.lower() == ".toml":
        return p.resolve().parent.name
    if p.is_dir():
        return p.resolve().name
    return p.name.split(".")[0]


def _episode_fingerprint(ep: Any) -> tuple:
    """What makes two episodes with the same key the same episode."""
    return (
        ep.instruction,
        tuple(np.round(np.asarray(ep.start, float), 4)),
        round(float(ep.start_yaw), 4),
        tuple(tuple(np.round(np.asarray(g, float), 4)) for g in ep.goals),
    )


def build_jobs(
    episodes: Iterable[str],
    *,
    waypoints: Sequence[int] = (1,),
    seed: int = 0,
    scene: str | None = None,
    scene_root: Path | None = None,
    profiles: int | None = None,
) -> list[Job]:
    """The job list of the EPISODES arguments, in a stable order.

    ``profiles``: a profile sweep, each episode once per response-profile draw ``0 .. N-1``.

    ``scene`` forces every episode of the files into that scene (name or path). Duplicates of the
    same episode (a scene name and its own episodes file) are kept once; two DIFFERENT episodes
    with the same key are an error (their results would overwrite each other).
    """

    args = list(episodes)
    if not args:
        raise ConfigError(
            "give at least one EPISODES argument: an episode file (.json, VLN-CE "
            ".json.gz) or a shipped scene name"
        )
    if profiles is not None and int(profiles) < 1:
        raise ConfigError(f"--profile-sweep must be a whole number >= 1, got {profiles}")
    draws = [None] if profiles is None else list(range(int(profiles)))
    wpcs = sorted({int(w) for w in waypoints})
    if not wpcs or wpcs[0] < 1:
        raise ConfigError(f"waypoints per call must be >= 1, got {list(waypoints)}")
    shipped = list_scenes()
    entries: list[tuple[str, str, str, str, Any]] = []  # split, scene, source, origin, episode
    for arg in args:
        if is_episode_file(arg):
            path = Path(arg)
            if not path.is_file():
                raise ConfigError(f"episode file {path} does not exist")
            split = split_name(path)
            for ep in load_episodes(path):
                if scene is not None:
                    name, src = forced_scene_name(scene, shipped), str(scene)
                else:
                    name, src = resolve_scene_id(ep.scene_id, scene_root, shipped)
                entries.append((split, name, src, str(path), ep))
        elif arg in shipped:
            loaded = load_scene(arg)
            if not loaded.episodes:
                raise ConfigError(f"shipped scene {arg!r} has no episodes; give an episode file")
            entries.extend((SHIPPED_SPLIT, arg, arg, arg, ep) for ep in loaded.episodes)
        else:
            raise ConfigError(
                f"EPISODES argument {arg!r} is neither an episode file (.json / .json.gz) nor a "
                f"shipped scene; shipped scenes: {', '.join(shipped) or '(none)'}"
            )
    seen: dict[tuple[str, str], tuple[tuple, str]] = {}
    unique: list[tuple[str, str, str, str, Any]] = []
    for entry in entries:
        split, name, _src, origin, ep = entry
        k = (name, str(ep.episode_id))
        fp = _episode_fingerprint(ep)
        if k in seen:
            if seen[k][0] != fp:
                raise ConfigError(
                    f"episode {ep.episode_id!r} of scene {name!r} appears twice with different "
                    f"content (in {seen[k][1]} and {origin}); results are keyed by (scene, "
                    "episode_id, waypoints_per_call), so evaluate these inputs into separate "
                    "--out folders"
                )
            continue
        seen[k] = (fp, origin)
        unique.append(entry)
    jobs = [
        Job(
            split=split,
            scene=name,
            scene_source=src,
            episode_id=str(ep.episode_id),
            waypoints_per_call=w,
            seed=episode_seed(seed, name, str(ep.episode_id)),
            source=origin,
            episode=ep,
            profile=p,
        )
        for (split, name, src, origin, ep) in unique
        for w in wpcs
        for p in draws
    ]
    jobs.sort(key=lambda j: (j.scene, j.waypoints_per_call, _natural(j.episode_id), j.profile or 0))
    return jobs


def _natural(text: str) -> tuple:
    """Sort key putting ``ep_2`` before ``ep_10``."""
    import re

    return tuple(int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text))
