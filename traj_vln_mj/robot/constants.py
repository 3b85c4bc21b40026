"""Unitree G1 (29-DoF, rev 1.0) constants: the ONE robot-constants module.

Names are the official ones (unitree_ros ``g1_29dof_rev_1_0.urdf`` / mjlab's ``g1.xml``); numbers
are from the same description and from ``shared/reference/facts.md``.
``tests/test_robot_constants.py`` checks every name and number here against the bundled MJCF
``assets/g1/g1_29dof.xml``.
Units: metres, radians.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Final


def _sides(*names: str) -> tuple[str, ...]:
    return tuple(f"{side}_{n}" for side in ("left", "right") for n in names)


_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_WAIST = ("waist_yaw", "waist_roll", "waist_pitch")
_ARM = (
    "shoulder_pitch",
    "shoulder_roll",
    "shoulder_yaw",
    "elbow",
    "wrist_roll",
    "wrist_pitch",
    "wrist_yaw",
)


class G1:
    """Names and numbers of the Unitree G1 29-DoF rev 1.0 (a namespace; do not instantiate)."""

    #: The root body; it carries the free joint. The robot base frame lies on the floor under it.
    ROOT_BODY: Final = "pelvis"
    #: Name of the root free joint in the bundled MJCF (other MJCFs may name it differently).
    FREE_JOINT: Final = "floating_base_joint"
    #: The body both cameras are mounted on by default.
    TORSO_BODY: Final = "torso_link"

    LEG_JOINTS: Final = _sides(*(f"{n}_joint" for n in _LEG))
    LEFT_LEG_JOINTS: Final = tuple(f"left_{n}_joint" for n in _LEG)
    RIGHT_LEG_JOINTS: Final = tuple(f"right_{n}_joint" for n in _LEG)
    WAIST_JOINTS: Final = tuple(f"{n}_joint" for n in _WAIST)
    LEFT_ARM_JOINTS: Final = tuple(f"left_{n}_joint" for n in _ARM)
    RIGHT_ARM_JOINTS: Final = tuple(f"right_{n}_joint" for n in _ARM)
    ARM_JOINTS: Final = LEFT_ARM_JOINTS + RIGHT_ARM_JOINTS
    #: The 29 hinge joints in the official (and the MJCF's) order.
    JOINT_NAMES: Final = (
        LEFT_LEG_JOINTS + RIGHT_LEG_JOINTS + WAIST_JOINTS + LEFT_ARM_JOINTS + RIGHT_ARM_JOINTS
    )

    #: The 30 bodies (links) of the 29-DoF G1 in the official order; a robot MJCF needs them all.
    BODY_NAMES: Final = (
        ("pelvis",)
        + tuple(f"left_{n}_link" for n in _LEG)
        + tuple(f"right_{n}_link" for n in _LEG)
        + ("waist_yaw_link", "waist_roll_link", "torso_link")
        + tuple(f"left_{n}_link" for n in _ARM)
        + tuple(f"right_{n}_link" for n in _ARM)
    )

    #: Sites of the bundled MJCF (another G1 MJCF need not have them).
    SITE_NAMES: Final = (
        "imu_in_pelvis",
        "left_foot",
        "right_foot",
        "imu_in_torso",
        "d435_link",
        "mid360_link",
        "left_palm",
        "right_palm",
    )
    #: Foot sites, at the centre of each sole (z = sole bottom).
    FOOT_SITES: Final = ("left_foot", "right_foot")

    #: Joint ranges (lower, upper) in radians, from the official description.
    JOINT_LIMITS: Final = MappingProxyType(
        {
            "left_hip_pitch_joint": (-2.5307, 2.8798),
            "left_hip_roll_joint": (-0.5236, 2.9671),
            "left_hip_yaw_joint": (-2.7576, 2.7576),
            "left_knee_joint": (-0.087267, 2.8798),
            "left_ankle_pitch_joint": (-0.87267, 0.5236),
            "left_ankle_roll_joint": (-0.2618, 0.2618),
            "right_hip_pitch_joint": (-2.5307, 2.8798),
            "right_hip_roll_joint": (-2.9671, 0.5236),
            "right_hip_yaw_joint": (-2.7576, 2.7576),
            "right_knee_joint": (-0.087267, 2.8798),
            "right_ankle_pitch_joint": (-0.87267, 0.5236),
            "right_ankle_roll_joint": (-0.2618, 0.2618),
            "waist_yaw_joint": (-2.618, 2.618),
            "waist_roll_joint": (-0.52, 0.52),
            "waist_pitch_joint": (-0.52, 0.52),
            "left_shoulder_pitch_joint": (-3.0892, 2.6704),
            "left_shoulder_roll_joint": (-1.5882, 2.2515),
            "left_shoulder_yaw_joint": (-2.618, 2.618),
            "left_elbow_joint": (-1.0472, 2.0944),
            "left_wrist_roll_joint": (-1.97222, 1.97222),
            "left_wrist_pitch_joint": (-1.61443, 1.61443),
            "left_wrist_yaw_joint": (-1.61443, 1.61443),
            "right_shoulder_pitch_joint": (-3.0892, 2.6704),
            "right_shoulder_roll_joint": (-2.2515, 1.5882),
            "right_shoulder_yaw_joint": (-2.618, 2.618),
            "right_elbow_joint": (-1.0472, 2.0944),
            "right_wrist_roll_joint": (-1.97222, 1.97222),
            "right_wrist_pitch_joint": (-1.61443, 1.61443),
            "right_wrist_yaw_joint": (-1.61443, 1.61443),
        }
    )

    #: Name of the standing keyframe in the bundled MJCF.
    STAND_KEYFRAME: Final = "stand"
    #: Standing joint pose (radians; joints not listed are 0): mjlab's HOME pose, knees bent 0.3 rad
    #: with the feet flat, elbows bent 1.28 rad so the forearms hang out of the head camera's view.
    STAND_JOINT_POSITIONS: Final = MappingProxyType(
        {
            "left_hip_pitch_joint": -0.1,
            "right_hip_pitch_joint": -0.1,
            "left_knee_joint": 0.3,
            "right_knee_joint": 0.3,
            "left_ankle_pitch_joint": -0.2,
            "right_ankle_pitch_joint": -0.2,
            "left_shoulder_pitch_joint": 0.2,
            "right_shoulder_pitch_joint": 0.2,
            "left_shoulder_roll_joint": 0.2,
            "right_shoulder_roll_joint": -0.2,
            "left_elbow_joint": 1.28,
            "right_elbow_joint": 1.28,
        }
    )
    #: Pelvis height (m) above the floor in the stand pose: the soles of the bundled MJCF touch
    #: z = 0 (mjlab's HOME keyframe uses 0.7837 for the same joint pose with its foot capsules).
    STAND_PELVIS_HEIGHT: Final = 0.7842
    #: Official pelvis height (m) with all joints at zero (straight legs; unitree_mujoco's
    #: g1_29dof.xml).
    ZERO_POSE_PELVIS_HEIGHT: Final = 0.793

    #: pelvis -> waist_roll_link translation (m) with the waist at zero (waist_yaw_link and
    #: torso_link coincide with their parents' frames).
    PELVIS_P_WAIST_ROLL: Final = (-0.0039635, 0.0, 0.044)
    #: Official D435i mount: fixed joint ``d435_joint`` from torso_link, URDF xyz (m) / rpy (rad).
    D435_PARENT: Final = "torso_link"
    D435_XYZ: Final = (0.0576235, 0.01753, 0.42987)
    D435_RPY: Final = (0.0, 0.8307767239493009, 0.0)
    #: pelvis -> d435_link translation (m) with the waist at zero (computed, facts.md).
    PELVIS_P_D435: Final = (0.05366, 0.01753, 0.47387)
    #: Livox MID-360 mount on torso_link, xyz (m) / rpy (rad).
    MID360_XYZ: Final = (0.0002835, 0.00003, 0.41618)
    MID360_RPY: Final = (0.0, 0.0401, 0.0)

    #: Camera names of the default mounts (``assets/g1/mounts.toml``).
    HEAD_CAMERA: Final = "head"
    NECK_CAMERA: Final = "neck"
    #: A mount ``<name>`` gets a MuJoCo camera ``<name>`` and a site ``<name>`` + this suffix whose
    #: frame is the OpenCV optical frame (``cam``) of that camera.
    CAMERA_SITE_SUFFIX: Final = "_cam"

    def __init__(self) -> None:  # pragma: no cover - a namespace
        raise TypeError("G1 is a namespace of constants")


def camera_site_name(camera: str) -> str:
    """Name of the site whose frame is the OpenCV optical frame of camera ``camera``."""
    return f"{camera}{G1.CAMERA_SITE_SUFFIX}"
