"""Rendered cameras: MuJoCo draws the configured intrinsics exactly and sees no robot geometry."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from traj_vln_mj.geometry import (
    invert_transform,
    pixel_rays,
    project_points,
    transform_points,
)
from traj_vln_mj.robot import G1, RobotState, attach_robot, load_mounts, robot_spec

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")

#: Target pixels (u, v) of the markers, spread over the image, and their depth (m).
TARGETS = np.array([[60.0, 50.0], [580.0, 70.0], [317.1, 248.8], [90.0, 430.0], [600.0, 410.0]])
DEPTH = 2.0
RADIUS = 0.012


def _pose(robot: RobotState) -> None:
    robot.set_joint_positions({"waist_yaw_joint": 0.2, "waist_pitch_joint": -0.1})
    robot.set_base_pose2d(0.4, -0.3, 0.7)


def _segment(model: mujoco.MjModel, data: mujoco.MjData, camera: str, w: int, h: int):
    with mujoco.Renderer(model, height=h, width=w) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=camera)
        seg = renderer.render()
    return seg[..., 0], seg[..., 1]


@pytest.mark.parametrize("camera", ["head", "neck"])
def test_marker_lands_on_the_predicted_pixel(camera):
    mounts = load_mounts()
    k = mounts[camera].intrinsics
    # where the markers go: the target pixels at DEPTH in front of the posed camera
    probe = robot_spec(mounts).compile()
    probe_robot = RobotState(probe, mujoco.MjData(probe))
    _pose(probe_robot)
    world_T_cam = probe_robot.world_T_cam(camera)
    points_world = transform_points(world_T_cam, pixel_rays(TARGETS, k) * DEPTH)

    world = mujoco.MjSpec()
    world.worldbody.add_light(pos=[0.0, 0.0, 4.0], dir=[0.0, 0.0, -1.0])
    marker_names = []
    for i, p in enumerate(points_world):
        marker_names.append(f"marker{i}")
        world.worldbody.add_geom(
            name=marker_names[-1],
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[RADIUS, 0, 0],
            pos=list(p),
            rgba=[1, 0, 0, 1],
        )
    attach_robot(world, mounts)
    model = world.compile()
    data = mujoco.MjData(model)
    robot = RobotState(model, data)
    _pose(robot)
    np.testing.assert_allclose(robot.world_T_cam(camera), world_T_cam, atol=1e-12)

    ids, types = _segment(model, data, camera, k.width, k.height)
    uv_pred, _ = project_points(
        transform_points(invert_transform(robot.world_T_cam(camera)), points_world), k
    )
    for i, name in enumerate(marker_names):
        gid = model.geom(name).id
        rows, cols = np.nonzero((ids == gid) & (types == mujoco.mjtObj.mjOBJ_GEOM))
        assert len(rows) > 20, name
        centroid = np.array([cols.mean(), rows.mean()])
        # measured: < 0.2 px; 0.5 px catches a half-pixel convention slip
        assert np.linalg.norm(centroid - uv_pred[i]) < 0.5, (name, centroid, uv_pred[i])
        np.testing.assert_allclose(uv_pred[i], TARGETS[i], atol=1e-6)


@pytest.mark.parametrize("camera", ["head", "neck"])
def test_cameras_do_not_see_the_robot(camera):
    mounts = load_mounts()
    k = mounts[camera].intrinsics
    model = robot_spec(mounts).compile()
    data = mujoco.MjData(model)
    robot = RobotState(model, data)
    robot.set_base_pose2d(0.0, 0.0, 0.0)  # stand pose
    ids, types = _segment(model, data, camera, k.width, k.height)
    seen = {
        model.geom(int(g)).name
        for g in np.unique(ids[(types == mujoco.mjtObj.mjOBJ_GEOM) & (ids >= 0)])
    }
    assert not seen, f"{camera} sees the robot's own geoms {sorted(seen)}"
    assert G1.HEAD_CAMERA in robot.camera_names
