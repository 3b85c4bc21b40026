"""The Unitree G1 (29-DoF rev 1.0): constants, MJCF, camera mounts, extrinsics (MuJoCo, pinocchio).

Frames follow :mod:`traj_vln_mj.geometry`: ``base`` on the floor under the pelvis (yaw only),
``cam`` the OpenCV optical frame, ``camlink`` the ROS camera body frame of a mount.
"""

from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1, camera_site_name
from traj_vln_mj.robot.extrinsics import PinocchioCameras
from traj_vln_mj.robot.model import (
    DEFAULT_ROBOT_XML,
    RobotState,
    attach_robot,
    body_state_mujoco,
    check_robot_spec,
    robot_spec,
    stand_qpos,
)
from traj_vln_mj.robot.mounts import (
    DEFAULT_MOUNTS_PATH,
    CameraMount,
    load_mounts,
    parse_mounts,
)

__all__ = [
    "BodyState",
    "DEFAULT_MOUNTS_PATH",
    "DEFAULT_ROBOT_XML",
    "G1",
    "CameraMount",
    "PinocchioCameras",
    "RobotState",
    "attach_robot",
    "body_state_mujoco",
    "camera_site_name",
    "check_robot_spec",
    "load_mounts",
    "parse_mounts",
    "robot_spec",
    "stand_qpos",
]
