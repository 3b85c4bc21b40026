"""Exceptions of traj_vln_mj.

Every error the package raises on purpose subclasses :class:`TrajVlnError`, so a caller can catch
them all with one clause. Messages say what was wrong and what is valid.
"""

from __future__ import annotations

from collections.abc import Iterable


class TrajVlnError(Exception):
    """Base class of every error raised by traj_vln_mj."""


class ConfigError(TrajVlnError, ValueError):
    """A configuration value or file is invalid (names the field and the file)."""


class UnknownNameError(TrajVlnError, KeyError):
    """A name (camera, scene, planner, body, ...) is not known; the message lists the known ones."""

    def __init__(self, kind: str, name: str, known: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.known = sorted(known)
        super().__init__(
            f"unknown {kind} {name!r}; known {kind}s: {', '.join(self.known) or '(none)'}"
        )

    def __str__(self) -> str:  # KeyError would quote the message otherwise
        return self.args[0]


class PlanParseError(TrajVlnError, ValueError):
    """A planner answer does not follow the plan grammar (stage 1 action or pixel trajectory)."""


class ImageError(TrajVlnError, ValueError):
    """An image has a shape or dtype that cannot be encoded (the message lists the valid ones)."""


class RenderBackendError(TrajVlnError, RuntimeError):
    """No headless OpenGL backend (EGL or OSMesa) could be used."""


class RobotModelError(TrajVlnError, ValueError):
    """The robot model is missing bodies, joints or sites that traj_vln_mj needs."""


class SceneError(TrajVlnError, ValueError):
    """A scene, mesh or scene config is invalid."""


class EpisodeError(TrajVlnError, ValueError):
    """An episode (start, goal, instruction, reference path) is invalid for its scene."""


class PlannerError(TrajVlnError, RuntimeError):
    """A planner could not be built or could not answer."""


class CalibrationError(TrajVlnError, ValueError):
    """Camera calibration input is unusable (no floor, too few markers, bad depth, ...)."""


class PlantError(TrajVlnError, RuntimeError):
    """The plant failed during an episode: the link to a robot (stale odometry, commands
    refused or unanswered). The episode ends as ``robot_error`` with its record kept."""


class UnreachableGoalError(EpisodeError):
    """A goal (or a point to walk to) is free floor but cannot be reached from the start."""
