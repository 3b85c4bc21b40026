"""What a fault scenario changes in a built world: the simulated response and unmapped boxes.

:func:`apply_conditions` is called by the eval worker before each episode when its settings carry
a simulated profile (``WorkerSettings.response_profile``) or unmapped boxes
(``WorkerSettings.unmapped_boxes``). The simulated profile is the ROBOT's (the plant's), never the
controller's belief: the response plant is rebuilt on it; the physics plant takes its command
front end, odometry drift and sensing. An unmapped box blocks the contact footprint of the
kinematic and response plants with the guard off (the robot bumps into it) while the scene's
walkable grid, which the planner and the metrics read, does not know it.

Frames: boxes ``(x, y, half_x, half_y)`` axis-aligned in the world, metres.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from traj_vln_mj.control.front_end import CommandFrontEnd
from traj_vln_mj.control.guard import ContactFootprint
from traj_vln_mj.control.odometry import OdometryDrift
from traj_vln_mj.control.response import ResponsePlant, ResponseProfile
from traj_vln_mj.control.sensing import BodyEstimator
from traj_vln_mj.errors import ConfigError

Box = tuple[float, float, float, float]


def apply_conditions(world: Any, profile: ResponseProfile | None, boxes: tuple[Box, ...]) -> None:
    """Give ``world`` the simulated ``profile`` (None: keep its plant's) and ``boxes``."""
    if profile is not None:
        _use_profile(world, profile)
    if boxes:
        footprint = _footprint_of(world.plant)
        footprint.blocked = with_boxes(footprint, boxes)


def _use_profile(world: Any, profile: ResponseProfile) -> None:
    plant = world.plant
    if isinstance(plant, ResponsePlant):
        world.plant = ResponsePlant(plant.base, profile)
        return
    if hasattr(plant, "front_end") and hasattr(plant, "drift"):  # the physics plant
        plant.front_end = CommandFrontEnd(profile.command)
        plant.drift = OdometryDrift(profile.odometry)
        plant.estimator = BodyEstimator(profile.sensing)
        return
    raise ConfigError(
        f"a simulated response profile needs the response or physics plant, not {plant.kind}"
    )


def _footprint_of(plant: Any) -> ContactFootprint:
    base = getattr(plant, "base", plant)
    footprint = getattr(base, "footprint", None)
    if not isinstance(footprint, ContactFootprint):
        raise ConfigError(
            "unmapped boxes need the guard off (--guard off) on the kinematic or response plant"
        )
    return footprint


def with_boxes(footprint: ContactFootprint, boxes: tuple[Box, ...]) -> np.ndarray:
    """The footprint's blocked cells (H, W) with every cell whose centre lies in a box (edges
    included) set."""
    blocked = footprint.blocked.copy()
    h, w = blocked.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    cx = footprint.origin[0] + jj * footprint.resolution
    cy = footprint.origin[1] + ii * footprint.resolution
    for x, y, hx, hy in boxes:
        blocked |= (np.abs(cx - x) <= hx + 1e-9) & (np.abs(cy - y) <= hy + 1e-9)
    return blocked


__all__ = ["Box", "apply_conditions", "with_boxes"]
