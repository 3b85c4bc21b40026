"""The physics plant in a shipped scene: obstacle boxes from the grid stop the walking body."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from traj_vln_mj.control.follower import Twist  # noqa: E402
from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy  # noqa: E402
from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig  # noqa: E402
from traj_vln_mj.robot import attach_robot  # noqa: E402
from traj_vln_mj.robot.physics_model import (  # noqa: E402
    OBSTACLE_GROUP,
    OBSTACLE_PREFIX,
    add_scene_obstacles,
    compile_physics_ready,
    obstacle_rectangles,
)
from traj_vln_mj.scene import load_scene  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    return load_scene("plain_room")


@pytest.fixture(scope="module")
def model(scene) -> mujoco.MjModel:
    spec = scene.make_spec()
    add_scene_obstacles(spec, scene)
    attach_robot(spec, {})
    return compile_physics_ready(spec)


def test_boxes_cover_the_blocked_cells_and_are_not_rendered(scene, model):
    """Every blocked cell centre lies in exactly one box (and no free cell's centre does); the
    boxes are in a group the cameras do not draw; the scene meshes stay visual-only."""
    blocked, band = scene.obstacle_cells()
    grid = scene.walkable
    boxes = [g for g in range(model.ngeom) if model.geom(g).name.startswith(OBSTACLE_PREFIX)]
    assert len(boxes) == len(obstacle_rectangles(blocked)) > 0
    ii, jj = np.mgrid[0 : grid.shape[0], 0 : grid.shape[1]]
    centres = grid.cell_to_world(np.stack([ii.ravel(), jj.ravel()], -1))
    inside = np.zeros(len(centres), int)
    for g in boxes:
        lo = model.geom_pos[g, :2] - model.geom_size[g, :2]
        hi = model.geom_pos[g, :2] + model.geom_size[g, :2]
        inside += np.all((centres > lo) & (centres < hi), axis=1)
        assert model.geom_pos[g, 2] - model.geom_size[g, 2] == pytest.approx(band[0])
        assert model.geom_pos[g, 2] + model.geom_size[g, 2] == pytest.approx(band[1])
        assert model.geom_group[g] == OBSTACLE_GROUP
    np.testing.assert_array_equal(inside, blocked.ravel().astype(int))
    assert mujoco.MjvOption().geomgroup[OBSTACLE_GROUP] == 0
    assert blocked[~grid.free].any() and not (blocked & grid.free).any()


def test_walking_into_a_wall_stops_at_the_wall(scene, model):
    """Grid guard off: 0.4 m/s toward the east wall (x = 5.95 m) for 10 s; the body touches it
    (contact collisions), stays in the room and stands."""
    try:
        policy = OnnxPolicy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    plant = PhysicsPlant(
        model,
        mujoco.MjData(model),
        scene.walkable,
        floor_z=scene.floor_z,
        policy=policy,
        config=PhysicsPlantConfig(grid_guard=False),
    )
    plant.reset(np.array([4.6, 3.0, 0.0]))
    steps = [plant.apply(Twist(0.4, 0.0, 0.0), 0.1) for _ in range(100)]
    assert plant.contact_collisions > 0
    assert 5.3 < plant.true_pose2d()[0] < 5.95
    assert not steps[-1].fell
