"""Navigation episodes: our JSON format (VLN-CE layout) and real VLN-CE ``.json.gz`` files.

Our files: ``{"up_axis": "z", "episodes": [...]}`` with VLN-CE field names; positions are world
xyz (z up, m); ``start_rotation`` is an [x, y, z, w] quaternion about +z: ``[0, 0, sin(yaw/2),
cos(yaw/2)]``, yaw = heading of the robot's +x (forward) axis.

VLN-CE / Habitat files (no ``up_axis`` field, or ``"up_axis": "y"``): y up. Positions convert as
``(x, y, z)_habitat -> (x, -z, y)_ours`` (a +90 deg rotation about x, same as the glTF import, so
an episode and its Matterport .glb stay aligned). Habitat's agent looks along its local -z; with
rotation q the forward vector is ``R(q) @ (0, 0, -1)``; converted to our frame its heading is our
yaw. For a pure rotation by theta about habitat +y this gives ``yaw = theta + pi/2``.
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from traj_vln_mj.atomic import atomic_write_bytes
from traj_vln_mj.errors import EpisodeError
from traj_vln_mj.geometry import quat_xyzw_to_yaw, yaw_to_quat_xyzw
from traj_vln_mj.scene.errors import (
    EpisodeFileNotFoundError,
    EpisodeFormatError,
    StartPoseError,
    UnreachableGoalError,
)
from traj_vln_mj.scene.walkable import WalkableGrid

UP_AXES = ("z", "y")
#: Shortest geodesic start-goal distance (m) of a shipped episode (R2R averages about 10 m; the
#: 3 m success radius must not contain the start).
MIN_SHIPPED_GEODESIC = 5.0
#: Clearance (m) the authored reference path keeps from walls and furniture where there is room
#: (a narrow doorway is passed in its middle): the path a careful walker takes, not one grazing
#: every corner.
REFERENCE_CLEARANCE = 0.45
WORLD_R_HABITAT = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # (x,y,z)_h -> (x,-z,y)


class ShortEpisodeError(EpisodeError):
    """An authored episode's geodesic start-goal distance is below the required minimum."""


@dataclass(frozen=True, eq=False)
class Episode:
    """One instruction-following episode in world coordinates (z up, metres, radians)."""

    episode_id: str
    scene_id: str
    instruction: str
    start: np.ndarray
    start_yaw: float
    goals: tuple[np.ndarray, ...]
    goal_radius: float = 3.0
    reference_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    geodesic_distance: float = float("nan")
    trajectory_id: str | None = None
    info: dict = field(default_factory=dict)

    @property
    def goal(self) -> np.ndarray:
        """THE goal (first of ``goals``), world xyz m."""
        return self.goals[0]


class _HasWalkable(Protocol):
    name: str
    walkable: WalkableGrid


# ----------------------------------------------------------------------------- conventions


def habitat_to_world(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """Habitat (y up) position(s) (..., 3) -> our world (z up)."""
    return np.asarray(p, float) @ WORLD_R_HABITAT.T


def world_to_habitat(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """Our world (z up) position(s) (..., 3) -> Habitat (y up)."""
    return np.asarray(p, float) @ WORLD_R_HABITAT


def habitat_quat_to_yaw(q_xyzw: Sequence[float]) -> float:
    """Habitat agent rotation [x, y, z, w] -> our yaw (rad) of the forward (+x base) axis."""
    fwd_h = Rotation.from_quat(np.asarray(q_xyzw, float)).apply([0.0, 0.0, -1.0])
    f = WORLD_R_HABITAT @ fwd_h
    return float(math.atan2(f[1], f[0]))


def yaw_to_habitat_quat(yaw: float) -> list[float]:
    """Our yaw (rad) -> Habitat [x, y, z, w] rotation about +y (theta = yaw - pi/2)."""
    return [float(v) for v in Rotation.from_euler("y", yaw - math.pi / 2).as_quat()]


# ----------------------------------------------------------------------------- reading


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise EpisodeFileNotFoundError(
            f"episode file not found: {path}; give an existing episodes .json or VLN-CE .json.gz"
        )
    try:
        if path.name.endswith(".gz"):
            with gzip.open(path, "rt") as f:
                return json.load(f)
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, EOFError) as exc:
        raise EpisodeFormatError(f"{path}: not valid (gzipped) JSON: {exc}") from exc


def _field(d: dict, key: str, where: str) -> Any:
    if key not in d:
        raise EpisodeFormatError(f"{where}: missing field {key!r}")
    return d[key]


def _xyz(v: Any, where: str) -> np.ndarray:
    a = np.asarray(v, float) if isinstance(v, list | tuple) else np.zeros(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise EpisodeFormatError(f"{where}: expected [x, y, z] finite numbers, got {v!r}")
    return a


def parse_episode(d: dict, up_axis: str, where: str) -> Episode:
    """One episode dict (VLN-CE field names) -> :class:`Episode` in our world frame."""
    conv = habitat_to_world if up_axis == "y" else (lambda p: np.asarray(p, float))
    start = conv(_xyz(_field(d, "start_position", where), f"{where}.start_position"))
    rot = _field(d, "start_rotation", where)
    if not (isinstance(rot, list) and len(rot) == 4):
        raise EpisodeFormatError(f"{where}.start_rotation: expected [x, y, z, w], got {rot!r}")
    yaw = habitat_quat_to_yaw(rot) if up_axis == "y" else quat_xyzw_to_yaw(rot)
    goals_raw = _field(d, "goals", where)
    if not isinstance(goals_raw, list) or not goals_raw:
        raise EpisodeFormatError(f"{where}.goals: need at least one {{position, radius}}")
    goals = tuple(
        conv(_xyz(_field(g, "position", f"{where}.goals[{k}]"), f"{where}.goals[{k}].position"))
        for k, g in enumerate(goals_raw)
    )
    radius = float(goals_raw[0].get("radius", 3.0) or 3.0)
    instr = _field(d, "instruction", where)
    text = instr.get("instruction_text") if isinstance(instr, dict) else instr
    if not isinstance(text, str):
        raise EpisodeFormatError(f"{where}.instruction: need {{'instruction_text': str}}")
    ref = d.get("reference_path") or []
    ref_arr = np.asarray(ref, float).reshape(-1, 3) if ref else np.zeros((0, 3))
    info = dict(d.get("info") or {})
    traj = d.get("trajectory_id")
    return Episode(
        episode_id=str(_field(d, "episode_id", where)),
        scene_id=str(_field(d, "scene_id", where)),
        instruction=text,
        start=start,
        start_yaw=yaw,
        goals=goals,
        goal_radius=radius,
        reference_path=conv(ref_arr) if len(ref_arr) else ref_arr,
        geodesic_distance=float(info.get("geodesic_distance", float("nan"))),
        trajectory_id=None if traj is None else str(traj),
        info=info,
    )


def scene_matches(scene_id: str, scene_name: str) -> bool:
    """Whether an episode's scene_id ("mp3d/<scan>/<scan>.glb" or a name) names scene_name."""
    stem = Path(scene_id).name.split(".")[0]
    return scene_id == scene_name or stem == scene_name or Path(scene_id).parent.name == scene_name


def load_episodes(
    path: str | Path, scene: _HasWalkable | None = None, filter_scene: bool = True
) -> tuple[Episode, ...]:
    """Read our episodes JSON or a VLN-CE ``.json(.gz)``; validate against ``scene`` if given.

    With a scene and ``filter_scene``, only episodes whose scene_id names the scene are kept (all
    of them if none matches: a file written for a single scene).
    """
    p = Path(path)
    data = _read_json(p)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise EpisodeFormatError(f"{p}: expected a JSON object with an 'episodes' list")
    up = str(data.get("up_axis", "y"))
    if up not in UP_AXES:
        raise EpisodeFormatError(f"{p}: up_axis {up!r} invalid; valid: {', '.join(UP_AXES)}")
    eps = tuple(parse_episode(d, up, f"{p} episodes[{k}]") for k, d in enumerate(data["episodes"]))
    if scene is not None:
        if filter_scene:
            mine = tuple(e for e in eps if scene_matches(e.scene_id, scene.name))
            eps = mine or eps
        for e in eps:
            validate_episode(e, scene.walkable, f"{p} episode {e.episode_id!r}")
    return eps


# ----------------------------------------------------------------------------- validation


def validate_episode(ep: Episode, grid: WalkableGrid, where: str = "episode") -> None:
    """Check that start and goal are on free floor and the goal is reachable from the start.

    Raises StartPoseError (start/goal in furniture or off the floor), UnreachableGoalError.
    """
    for what, p in (("start", ep.start), ("goal", ep.goal)):
        if not grid.is_free(p[:2]):
            on_floor = (
                grid.floor is not None
                and grid.in_bounds(grid.world_to_cell(p[:2]))
                and grid.floor[tuple(grid.world_to_cell(p[:2]))]
            )
            reason = "too close to walls/furniture" if on_floor else "outside the walkable floor"
            try:
                hint = f"; the nearest free point is {np.round(grid.snap(p[:2]), 2).tolist()}"
            except ValueError:
                hint = ""
            raise StartPoseError(
                f"{where}: {what} {np.round(p, 3).tolist()} is {reason} "
                f"(robot radius {grid.robot_radius} m){hint}"
            )
    d = grid.geodesic_distance(ep.start[:2], ep.goal[:2])
    if not np.isfinite(d):
        raise UnreachableGoalError(
            f"{where}: goal {np.round(ep.goal, 3).tolist()} cannot be "
            f"reached from start {np.round(ep.start, 3).tolist()} on the "
            "walkable floor; move the goal or open a doorway"
        )


def make_episode(
    grid: WalkableGrid,
    episode_id: str,
    scene_id: str,
    instruction: str,
    start_xy: Sequence[float],
    start_yaw: float,
    goal_xy: Sequence[float],
    floor_z: float = 0.0,
    trajectory_id: str | None = None,
    goal_radius: float = 3.0,
    *,
    min_geodesic: float = 0.0,
    reference_clearance: float = REFERENCE_CLEARANCE,
) -> Episode:
    """Author an episode on the walkable grid (world xy m, yaw rad, z = ``floor_z``).

    ``geodesic_distance`` is the fast-marching geodesic start-goal distance (VLN-CE's
    ``geodesic_distance``); the reference path is the geodesic that keeps
    ``reference_clearance`` m from obstacles where there is room
    (:meth:`~traj_vln_mj.scene.walkable.WalkableGrid.safe_path`, 0 = the shortest path),
    points <= 0.25 m apart. Raises :class:`ShortEpisodeError` when the geodesic is below
    ``min_geodesic`` m, besides :func:`validate_episode`'s errors.
    """
    start = np.array([start_xy[0], start_xy[1], floor_z], float)
    goal = np.array([goal_xy[0], goal_xy[1], floor_z], float)
    ep = Episode(episode_id, scene_id, instruction, start, float(start_yaw), (goal,), goal_radius)
    validate_episode(ep, grid, f"episode {episode_id!r}")
    geodesic = float(grid.geodesic_distance(start[:2], goal[:2]))
    if geodesic < min_geodesic:
        raise ShortEpisodeError(
            f"episode {episode_id!r}: geodesic start-goal distance {geodesic:.2f} m is below "
            f"the required {min_geodesic:.2f} m; move the start or the goal farther apart"
        )
    path2 = grid.safe_path(start[:2], goal[:2], clearance=reference_clearance, spacing=0.25)
    ref = np.column_stack([path2, np.full(len(path2), floor_z)])
    length = float(np.sum(np.linalg.norm(np.diff(path2, axis=0), axis=1)))
    return Episode(
        episode_id,
        scene_id,
        instruction,
        start,
        float(start_yaw),
        (goal,),
        goal_radius,
        ref,
        geodesic,
        trajectory_id,
        {"geodesic_distance": geodesic, "reference_length": length},
    )


# ----------------------------------------------------------------------------- writing


def episode_to_dict(ep: Episode, up_axis: str = "z") -> dict:
    """Serialise an episode (VLN-CE field names) in the given up-axis convention."""
    conv = world_to_habitat if up_axis == "y" else (lambda p: np.asarray(p, float))
    rot = (
        yaw_to_habitat_quat(ep.start_yaw)
        if up_axis == "y"
        else yaw_to_quat_xyzw(ep.start_yaw).tolist()
    )
    info = {k: v for k, v in ep.info.items() if isinstance(v, str | int | float | bool)}
    info["geodesic_distance"] = float(ep.geodesic_distance)
    return {
        "episode_id": ep.episode_id,
        "trajectory_id": ep.trajectory_id,
        "scene_id": ep.scene_id,
        "start_position": np.round(conv(ep.start), 4).tolist(),
        "start_rotation": [round(float(x), 6) for x in rot],
        "goals": [
            {"position": np.round(conv(g), 4).tolist(), "radius": ep.goal_radius} for g in ep.goals
        ],
        "instruction": {"instruction_text": ep.instruction},
        "reference_path": np.round(conv(ep.reference_path), 4).tolist()
        if len(ep.reference_path)
        else [],
        "info": info,
    }


def save_episodes(path: str | Path, episodes: Sequence[Episode], up_axis: str = "z") -> None:
    """Write episodes atomically as our JSON (``up_axis`` "z") or VLN-CE style ("y"; .gz ok)."""
    if up_axis not in UP_AXES:
        raise EpisodeFormatError(f"up_axis {up_axis!r} invalid; valid: {', '.join(UP_AXES)}")
    p = Path(path)
    rows = ",\n".join(json.dumps(episode_to_dict(e, up_axis)) for e in episodes)
    text = f'{{"up_axis": "{up_axis}", "episodes": [\n{rows}\n]}}\n'.encode()  # one per line
    atomic_write_bytes(p, gzip.compress(text) if p.name.endswith(".gz") else text)
