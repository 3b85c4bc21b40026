"""Camera extrinsics from joint states with pinocchio: what the real robot runs.

:class:`PinocchioCameras` builds a pinocchio model from the same robot spec MuJoCo uses
(:func:`traj_vln_mj.robot.robot_spec`, written out with ``spec.to_xml()``); each camera's
optical-frame site ``<name>_cam`` becomes a pinocchio frame. ``base_T_cam`` then follows from
forward kinematics of the joint positions alone, with the pelvis upright at its standing height
above the floor (the base frame is on the floor under the pelvis, yaw only).
"""

# ruff: noqa: N802, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pinocchio as pin

from traj_vln_mj.errors import ConfigError, RobotModelError, UnknownNameError
from traj_vln_mj.geometry import (
    make_transform,
    rot_z,
)
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1, camera_site_name
from traj_vln_mj.robot.model import robot_spec
from traj_vln_mj.robot.mounts import DEFAULT_MOUNTS_PATH, CameraMount, load_mounts


def _se3_to_matrix(m: pin.SE3) -> np.ndarray:
    return make_transform(np.array(m.rotation), np.array(m.translation))


class PinocchioCameras:
    """Pinocchio forward kinematics of the G1 and its mounted cameras.

    ``mjcf_path``: the robot MJCF (default: the bundled G1); ``mounts``: the camera mounts
    (default: ``assets/g1/mounts.toml``). Joint positions are radians by official joint name.
    """

    def __init__(
        self,
        mjcf_path: str | Path | None = None,
        mounts: Mapping[str, CameraMount] | None = None,
    ) -> None:
        self.mounts = dict(mounts) if mounts is not None else load_mounts(DEFAULT_MOUNTS_PATH)
        spec = robot_spec(self.mounts, robot_xml=mjcf_path)
        with tempfile.TemporaryDirectory(prefix="traj_vln_mj_pin_") as tmp:
            path = Path(tmp) / "robot.xml"
            path.write_text(spec.to_xml(), encoding="utf-8")
            try:
                self.model = pin.buildModelFromMJCF(str(path))
            except Exception as err:  # pinocchio raises std::exception subclasses
                raise RobotModelError(f"pinocchio cannot read the robot MJCF: {err}") from None
        self.data = self.model.createData()
        m = self.model
        self._frames: dict[str, int] = {}
        for name in self.mounts:
            site = camera_site_name(name)
            if not m.existFrame(site):
                raise RobotModelError(f"pinocchio model has no frame {site!r} for camera {name!r}")
            self._frames[name] = m.getFrameId(site)
        if not m.existFrame(G1.ROOT_BODY, pin.FrameType.BODY):
            raise RobotModelError(f"pinocchio model has no body frame {G1.ROOT_BODY!r}")
        self._pelvis_frame = m.getFrameId(G1.ROOT_BODY, pin.FrameType.BODY)
        pelvis = m.frames[self._pelvis_frame]
        self._root_joint = pelvis.parentJoint
        if m.joints[self._root_joint].shortname() != "JointModelFreeFlyer":
            raise RobotModelError(f"{G1.ROOT_BODY!r} does not hang from a free joint in pinocchio")
        # world_T_pelvis = jointPlacement * M(q_free) * joint_T_pelvis
        self._placement_inv = m.jointPlacements[self._root_joint].inverse()
        self._pelvis_in_joint_inv = pelvis.placement.inverse()
        self._idx_q: dict[str, int] = {}
        for name in G1.JOINT_NAMES:
            if not m.existJointName(name):
                raise RobotModelError(f"pinocchio model has no joint {name!r}")
            jid = m.getJointId(name)
            if m.joints[jid].nq != 1:
                raise RobotModelError(f"joint {name!r} is not a 1-DoF joint in pinocchio")
            self._idx_q[name] = m.joints[jid].idx_q

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names of the mounted cameras."""
        return tuple(self._frames)

    def q(
        self,
        body: BodyState | Mapping[str, float] | None = None,
        base_pose2d: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        floor_z: float = 0.0,
    ) -> np.ndarray:
        """Pinocchio configuration of the robot in ``body`` (joints, pelvis attitude and height;
        a plain mapping is joint positions with the pelvis upright at the standing height) over
        the 2D base pose ``(x, y, yaw)`` on a floor at ``floor_z``."""
        body = as_body_state(body)
        values = {name: float(G1.STAND_JOINT_POSITIONS.get(name, 0.0)) for name in G1.JOINT_NAMES}
        for name, value in body.joint_positions.items():
            if name not in self._idx_q:
                raise UnknownNameError("joint", name, G1.JOINT_NAMES)
            if not math.isfinite(float(value)):
                raise ConfigError(f"joint {name}: position {value} is not finite")
            values[name] = float(value)
        x, y, yaw = (float(v) for v in base_pose2d)
        world_R_pelvis = rot_z(yaw) @ body.base_R_pelvis()
        world_T_pelvis = pin.SE3(world_R_pelvis, np.array([x, y, floor_z + body.pelvis_height]))
        free = self._placement_inv * world_T_pelvis * self._pelvis_in_joint_inv
        q = pin.neutral(self.model)
        iq = self.model.joints[self._root_joint].idx_q
        q[iq : iq + 7] = pin.SE3ToXYZQUAT(free)
        for name, value in values.items():
            q[self._idx_q[name]] = value
        return q

    def world_T_cam(
        self,
        name: str,
        body: BodyState | Mapping[str, float] | None = None,
        base_pose2d: tuple[float, float, float] = (0.0, 0.0, 0.0),
        *,
        floor_z: float = 0.0,
    ) -> np.ndarray:
        """4x4 world pose of camera ``name``'s optical frame (see :meth:`q` for the arguments)."""
        if name not in self._frames:
            raise UnknownNameError("camera", name, self._frames)
        q = self.q(body, base_pose2d, floor_z=floor_z)
        pin.framesForwardKinematics(self.model, self.data, q)
        return _se3_to_matrix(self.data.oMf[self._frames[name]])

    def base_T_cam(
        self, name: str, body: BodyState | Mapping[str, float] | None = None
    ) -> np.ndarray:
        """4x4 pose of camera ``name``'s optical frame in the base frame (on the floor under the
        pelvis, yaw only): THE robot's ``base_T_cam``, used in simulation, calibration and on the
        real robot alike.

        ``base_T_cam = base_T_pelvis(roll, pitch, height) @ pelvis_T_parent(joints) @ mount``, by
        forward kinematics of ``body`` (:class:`~traj_vln_mj.robot.body_state.BodyState`: joint
        positions, the pelvis roll and pitch an IMU gives, pelvis height; a plain mapping is joint
        positions with the pelvis upright at the standing height; None is the stand pose).
        """
        return self.world_T_cam(name, body)


def as_body_state(body: BodyState | Mapping[str, float] | None) -> BodyState:
    """``body`` as a :class:`BodyState` (a mapping is joint positions, pelvis upright at the
    standing height; None is the stand pose)."""
    if isinstance(body, BodyState):
        return body
    return BodyState(joint_positions=dict(body or {}))
