"""Specific scene and episode errors (all subclass :mod:`traj_vln_mj.errors` base classes)."""

from __future__ import annotations

from traj_vln_mj.errors import EpisodeError, SceneError, UnreachableGoalError


class SceneFileNotFoundError(SceneError):
    """A scene, mesh or episode file does not exist."""


class UnsupportedFormatError(SceneError):
    """A mesh file has a format the importer cannot read (the message lists supported ones)."""


class EmptyMeshError(SceneError):
    """A mesh file holds no triangles (e.g. a point cloud or an empty scene)."""


class NonFiniteMeshError(SceneError):
    """A mesh has NaN or infinite vertex coordinates."""


class AmbiguousUpAxisError(SceneError):
    """A mesh file without an up-axis convention (OBJ, PLY, STL) whose geometry does not say
    which way is up; the message names the two likeliest axes and the ``--up-axis`` to pass."""


class NoWalkableFloorError(SceneError):
    """No free floor cell was found for the robot's footprint."""


class EpisodeFileNotFoundError(EpisodeError):
    """An episode file does not exist."""


class EpisodeFormatError(EpisodeError):
    """An episode file is malformed (missing field, wrong shape, unknown up axis)."""


class StartPoseError(EpisodeError):
    """An episode start (or goal) lies inside furniture/walls or outside the walkable floor."""


__all__ = [
    "AmbiguousUpAxisError",
    "EmptyMeshError",
    "EpisodeFileNotFoundError",
    "EpisodeFormatError",
    "NoWalkableFloorError",
    "NonFiniteMeshError",
    "SceneFileNotFoundError",
    "StartPoseError",
    "UnreachableGoalError",  # the package's one class, re-exported for the scene modules
    "UnsupportedFormatError",
]
