"""The seam between the real-robot logic and whatever realises its twists: :class:`Plant`.

The episode loop (the robot's own logic) sends a :class:`~traj_vln_mj.control.follower.Twist`
every control period and reads back the robot's *estimate* of its pose (odometry) and the body
state it needs for ``base_T_cam`` (joint positions and the pelvis attitude an IMU gives). A
simulated plant (kinematic, physics, response) also knows the *true* pose, which only metrics and
the recorder read (:class:`SimulatedPlant`). The hardware base over the Unitree SDK implements
:class:`Plant` alone.

Frames: world z up, metres, radians; a 2D pose is ``(x, y, yaw)`` of the base frame (on the floor
under the pelvis, yaw only).
"""

from __future__ import annotations

from enum import StrEnum
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.robot.body_state import BodyState


class PlantKind(StrEnum):
    """Which plant realises the twists (``--plant``)."""

    KINEMATIC = "kinematic"
    PHYSICS = "physics"
    RESPONSE = "response"
    SDK = "sdk"


class PlantStep(NamedTuple):
    """Outcome of one control period.

    ``pose2d``: the robot's odometry estimate (x, y, yaw) after the period. ``collided``: the body
    touched (or the grid refused motion into) an obstacle in this period. ``fell``: the robot fell
    (pelvis too low or torso tilted too far; only plants that can fall set it).
    """

    pose2d: np.ndarray
    collided: bool
    fell: bool = False


@runtime_checkable
class Plant(Protocol):
    """What the episode loop needs from whatever realises a twist (simulation or hardware)."""

    kind: PlantKind
    #: Control periods so far in this episode in which the robot collided.
    collisions: int

    @property
    def time(self) -> float:
        """Seconds since :meth:`reset` (simulated time, or wall time on hardware)."""

    def reset(self, pose2d: np.ndarray) -> None:
        """Start an episode with the robot standing at ``pose2d`` (x, y, yaw); time restarts at 0.

        On hardware ``pose2d`` sets the odometry origin: the robot is not moved."""

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Command ``twist`` (base frame) for one control period of ``dt`` seconds."""

    def stop(self) -> int | None:
        """Stop now: on hardware ``StopMove`` (returns the robot's code); a simulated plant drops
        whatever command it holds (zero twist at once, no lapse) and returns None."""

    def odometry(self) -> np.ndarray:
        """The robot's own estimate of its base pose (x, y, yaw): what the controller reads."""

    def body_state(self) -> BodyState:
        """Joint positions and pelvis attitude now, for ``base_T_cam``."""


@runtime_checkable
class SimulatedPlant(Plant, Protocol):
    """A plant in simulation: it also knows the truth, which only metrics and recording read."""

    def true_pose2d(self) -> np.ndarray:
        """The true base pose (x, y, yaw)."""


@runtime_checkable
class CoastingPlant(Plant, Protocol):
    """A plant that can let time pass with no new command, as the robot's command stream does
    while the planner thinks: the last command stays valid for its duration, then lapses."""

    def coast(self, dt: float) -> PlantStep:
        """Let ``dt`` seconds pass without sending a command."""


__all__ = ["BodyState", "CoastingPlant", "Plant", "PlantKind", "PlantStep", "SimulatedPlant"]
