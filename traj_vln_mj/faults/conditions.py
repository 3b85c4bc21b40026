"""What a fault scenario changes in a built world: the simulated response profile.

:func:`apply_conditions` is called by the eval worker before each episode when its settings carry
a simulated profile (``WorkerSettings.response_profile``) or unmapped boxes. The simulated profile
is the ROBOT's (the plant's), never the controller's belief: the response plant is rebuilt on it;
the physics plant takes its command front end, odometry drift and sensing.

The scenario's unmapped boxes (``WorkerSettings.unmapped_boxes``, :data:`Box`) must exist before
the world's model compiles, so the worker hands them to :func:`~traj_vln_mj.world.build_world`
(``unmapped_boxes``), which gives them to the contact geometry of every plant
(:class:`~traj_vln_mj.robot.physics_model.WithUnmappedBoxes`: the physics world's collision
boxes, the guard-off contact footprint of the kinematic and response plants) while the scene's
walkable grid, which the planner and the metrics read, does not know them; here they are only
checked to be the world's.
"""

from __future__ import annotations

from typing import Any

from traj_vln_mj.control.front_end import CommandFrontEnd
from traj_vln_mj.control.odometry import OdometryDrift
from traj_vln_mj.control.response import ResponsePlant, ResponseProfile
from traj_vln_mj.control.sensing import BodyEstimator
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.robot.physics_model import Box


def apply_conditions(
    world: Any, profile: ResponseProfile | None, boxes: tuple[Box, ...] = ()
) -> None:
    """Give ``world``'s plant the simulated ``profile`` (None: keep its plant's); ``boxes`` must
    be the ones ``world`` was built with (a :class:`ConfigError` otherwise)."""
    if tuple(boxes) != tuple(getattr(world, "unmapped_boxes", ())):
        raise ConfigError(
            "unmapped boxes are part of the world's model: build it with "
            "build_world(unmapped_boxes=...), they cannot be added to a built world"
        )
    if profile is None:
        return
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


__all__ = ["Box", "apply_conditions"]
