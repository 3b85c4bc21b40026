"""What the episode loop drives and reads: :class:`EpisodeIO` (below ``world``, above ``control``).

A simulated :class:`~traj_vln_mj.world.World` hands one out (``World.episode_io()``); ``deploy``
builds one for the real robot or the twin. The loop talks only to it: a
:class:`~traj_vln_mj.control.base.Plant` (it sends twists, reads odometry and body state), a
:class:`~traj_vln_mj.sensors.FrameSource` (RGB-D frames) and the robot's camera model; the scene
(walkable grid, goal, metrics) exists in simulation only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from traj_vln_mj.control.base import Plant
from traj_vln_mj.robot.mounts import CameraMount
from traj_vln_mj.sensors import FrameSource

if TYPE_CHECKING:  # pinocchio is imported where the camera model is built
    from traj_vln_mj.robot.extrinsics import PinocchioCameras
    from traj_vln_mj.scene import Scene


@dataclass(frozen=True, kw_only=True)
class EpisodeIO:
    """What the loop drives and reads.

    ``plant``: realises twists, reports odometry and body state. ``frames``: RGB-D frames.
    ``cameras``: the robot's camera model (``base_T_cam(camera, body_state)``), built from
    ``mounts``, the mounts the robot BELIEVES (``believed``: they differ from the rendered truth).
    ``scene``: the simulated scene (walkable grid, objects) or None on a real robot.
    ``reseed``: reseeds the frame source's noise with the episode's seed (a reused world then
    gives the same episode); None where there is nothing to reseed.
    """

    plant: Plant
    frames: FrameSource
    cameras: PinocchioCameras
    mounts: dict[str, CameraMount]
    believed: bool = False
    scene: Scene | None = None
    reseed: Callable[[int], None] | None = None
