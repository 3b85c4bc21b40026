"""base_T_cam two ways: MuJoCo kinematics vs pinocchio forward kinematics of the same MJCF."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.geometry import invert_transform, rot_z, world_T_base_from_pose2d
from traj_vln_mj.robot import (
    DEFAULT_ROBOT_XML,
    G1,
    PinocchioCameras,
    RobotState,
    load_mounts,
    robot_spec,
)
from traj_vln_mj.robot.body_state import BodyState, roll_pitch_in_yaw_frame


@pytest.fixture(scope="module")
def both():
    mounts = load_mounts()
    model = robot_spec(mounts).compile()
    return RobotState(model, mujoco.MjData(model)), PinocchioCameras(DEFAULT_ROBOT_XML, mounts)


def test_mujoco_and_pinocchio_agree_over_random_configurations(both):
    robot, pin_cams = both
    rng = np.random.default_rng(20)
    assert pin_cams.camera_names == robot.camera_names == ("head", "neck")
    for i in range(20):
        q = {name: rng.uniform(*G1.JOINT_LIMITS[name]) for name in G1.WAIST_JOINTS}
        if i % 2:  # legs and arms too, every other sample
            q |= {n: rng.uniform(*G1.JOINT_LIMITS[n]) for n in G1.LEG_JOINTS + G1.ARM_JOINTS}
        pose = (rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-np.pi, np.pi))
        floor_z = rng.uniform(-1.0, 1.0)
        robot.set_joint_positions(q)
        robot.set_base_pose2d(*pose, floor_z=floor_z)
        for name in robot.camera_names:
            expected = robot.base_T_cam(name)
            got = pin_cams.base_T_cam(name, q)  # the base frame does not depend on the pose
            np.testing.assert_allclose(got, expected, atol=1e-9, rtol=0)
            np.testing.assert_allclose(
                pin_cams.world_T_cam(name, q, pose, floor_z=floor_z),
                robot.world_T_cam(name),
                atol=1e-9,
                rtol=0,
            )
    robot.set_joint_positions(dict(G1.STAND_JOINT_POSITIONS) | dict.fromkeys(G1.WAIST_JOINTS, 0.0))


def test_tilted_pelvis_matches_mujoco(both):
    """A rolled and pitched pelvis (a walking robot's IMU reading) moves base_T_cam exactly as
    MuJoCo's kinematics of the same configuration do."""
    robot, pin_cams = both
    rng = np.random.default_rng(3)
    for _ in range(10):
        q = {name: rng.uniform(*G1.JOINT_LIMITS[name]) for name in G1.WAIST_JOINTS}
        body = BodyState(
            joint_positions=q,
            pelvis_roll=rng.uniform(-0.2, 0.2),
            pelvis_pitch=rng.uniform(-0.2, 0.2),
            pelvis_height=rng.uniform(0.70, 0.80),
        )
        yaw = rng.uniform(-np.pi, np.pi)
        robot.set_joint_positions(q)
        robot.set_base_pose2d(1.0, -2.0, yaw, pelvis_height=body.pelvis_height)
        world_R_pelvis = rot_z(yaw) @ body.base_R_pelvis()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, world_R_pelvis.reshape(-1))
        adr = robot.model.jnt_qposadr[0]
        robot.data.qpos[adr + 3 : adr + 7] = quat
        mujoco.mj_kinematics(robot.model, robot.data)
        mujoco.mj_camlight(robot.model, robot.data)
        world_T_base = world_T_base_from_pose2d(1.0, -2.0, yaw)
        for name in robot.camera_names:
            truth = invert_transform(world_T_base) @ robot.world_T_cam(name)
            np.testing.assert_allclose(pin_cams.base_T_cam(name, body), truth, atol=1e-9)
        assert roll_pitch_in_yaw_frame(rot_z(-yaw) @ world_R_pelvis) == pytest.approx(
            (body.pelvis_roll, body.pelvis_pitch), abs=1e-12
        )
    robot.set_joint_positions(dict(G1.STAND_JOINT_POSITIONS) | dict.fromkeys(G1.WAIST_JOINTS, 0.0))


def test_defaults_are_the_stand_pose(both):
    robot, pin_cams = both
    robot.set_joint_positions({n: G1.STAND_JOINT_POSITIONS.get(n, 0.0) for n in G1.JOINT_NAMES})
    robot.set_base_pose2d(0.0, 0.0, 0.0)
    for name in robot.camera_names:
        np.testing.assert_allclose(pin_cams.base_T_cam(name), robot.base_T_cam(name), atol=1e-9)


def test_waist_moves_the_cameras(both):
    _, pin_cams = both
    a = pin_cams.base_T_cam("head")
    b = pin_cams.base_T_cam("head", {"waist_pitch_joint": 0.3})
    assert np.abs(a - b).max() > 0.05
    # legs do not move the torso-mounted cameras (the pelvis is held at its height)
    c = pin_cams.base_T_cam("head", {"left_knee_joint": 1.0})
    np.testing.assert_allclose(a, c, atol=1e-12)


def test_pinocchio_unknown_names(both):
    _, pin_cams = both
    with pytest.raises(UnknownNameError) as info:
        pin_cams.base_T_cam("wrist")
    assert "head" in str(info.value)
    with pytest.raises(UnknownNameError) as info:
        pin_cams.base_T_cam("head", {"neck_joint": 0.0})
    assert "waist_yaw_joint" in str(info.value)


def test_default_construction():
    cams = PinocchioCameras()
    assert cams.camera_names == ("head", "neck")
    assert cams.base_T_cam("head")[2, 3] == pytest.approx(
        G1.STAND_PELVIS_HEIGHT + 0.47387, abs=1e-3
    )
