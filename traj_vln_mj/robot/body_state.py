"""What the robot knows of its own body at an instant: joint positions and pelvis attitude.

This is the input of the one ``base_T_cam`` computation
(:meth:`traj_vln_mj.robot.PinocchioCameras.base_T_cam`): on the real G1 it comes from
``rt/lowstate`` (motor positions, IMU roll and pitch) and the pelvis height the locomotion
controller keeps; in simulation from the plant's ``MjData``. Pure data, no MuJoCo import.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from traj_vln_mj.robot.constants import G1


@dataclass(frozen=True, kw_only=True)
class BodyState:
    """Joint positions and pelvis attitude relative to the yaw-only base frame.

    ``joint_positions``: radians by official joint name (missing joints: the stand pose).
    ``pelvis_roll`` / ``pelvis_pitch``: radians, the pelvis attitude relative to the base frame
    (on the floor under the pelvis, yaw only), as an IMU gives it (ZYX Euler: roll about x, pitch
    about y). ``pelvis_height``: metres of the pelvis origin above the floor.
    """

    joint_positions: Mapping[str, float] = field(default_factory=dict)
    pelvis_roll: float = 0.0
    pelvis_pitch: float = 0.0
    pelvis_height: float = G1.STAND_PELVIS_HEIGHT

    def base_R_pelvis(self) -> np.ndarray:
        """3x3 rotation of the pelvis in the base frame: ``Ry(pitch) @ Rx(roll)``."""
        cr, sr = math.cos(self.pelvis_roll), math.sin(self.pelvis_roll)
        cp, sp = math.cos(self.pelvis_pitch), math.sin(self.pelvis_pitch)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        return ry @ rx


def roll_pitch_in_yaw_frame(world_R_body: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (radians) of a body relative to its own yaw-only frame (ZYX Euler angles).

    The inverse of :meth:`BodyState.base_R_pelvis` after removing the yaw.
    """
    r = np.asarray(world_R_body, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    roll = math.atan2(float(r[2, 1]), float(r[2, 2]))
    return roll, pitch


__all__ = ["BodyState", "roll_pitch_in_yaw_frame"]
