"""The calibration scene in MuJoCo: a floor, the printed mat (markers + ChArUco board), the G1.

A thin wrapper around MuJoCo (built with ``mujoco.MjSpec``, no XML): the mat is one textured quad
mesh whose texture is :meth:`CalibrationTarget.mat_image` (generated with ``cv2.aruco`` at build
time, nothing binary is committed). The robot stands at the world origin with yaw 0, so the world
frame IS the base frame of the target layout. Frames are rendered with the mounts the rig was
built with (the "true" mounts of a simulated check).
"""

# ruff: noqa: N802 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.physics import PhysicsPlant
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import transform_points
from traj_vln_mj.robot import CameraMount, RobotState
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.physics_model import compile_physics_ready
from traj_vln_mj.sensors import Frame, RgbdSensors
from traj_vln_mj.world import compile_with_robot, make_sensors

_MAT = "calib/mat"


def _add_mat(
    spec: mujoco.MjSpec, target: CalibrationTarget, base_T_layout: np.ndarray | None = None
) -> None:
    img = np.ascontiguousarray(target.mat_image())
    h, w = img.shape[:2]
    tex = spec.add_texture(
        name=f"{_MAT}_tex", type=mujoco.mjtTexture.mjTEXTURE_2D, width=w, height=h, nchannel=3
    )
    tex.data = img.tobytes()
    mat = spec.add_material(name=f"{_MAT}_mat", specular=0.0, shininess=0.0, reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    # corners in mat edge coordinates -> base points; texcoord (s, t) = (a / W, b / H)
    ab = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    verts = target.mat_to_base(ab)
    if base_T_layout is not None:  # the mat laid off the layout's placement
        verts = transform_points(base_T_layout, verts)
    st = ab / np.array([w, h], dtype=np.float64)
    mesh = spec.add_mesh(name=_MAT)
    mesh.uservert = verts.astype(np.float32).ravel()
    # counter-clockwise seen from above (+z): TL(0) BL(3) BR(2), TL(0) BR(2) TR(1)
    mesh.userface = np.array([0, 3, 2, 0, 2, 1], dtype=np.int32)
    mesh.usertexcoord = st.astype(np.float32).ravel()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    spec.worldbody.add_geom(
        name=_MAT,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=_MAT,
        material=mat.name,
        contype=0,
        conaffinity=0,
        mass=0.0,
        density=0.0,
    )


def calibration_spec(
    target: CalibrationTarget,
    *,
    floor_rgb=(0.45, 0.45, 0.43),
    base_T_layout: np.ndarray | None = None,
) -> mujoco.MjSpec:
    """MjSpec of the calibration scene without the robot: grey floor, the mat, even lighting.

    ``base_T_layout``: 4x4 pose of the layout frame (the frame the target's layout describes,
    nominally the base frame) where the mat actually lies; None = exactly as the layout says."""
    spec = mujoco.MjSpec()
    spec.modelname = "calibration"
    spec.compiler.degree = False
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 0
    spec.visual.headlight.ambient = [0.5, 0.5, 0.5]
    spec.visual.headlight.diffuse = [0.3, 0.3, 0.3]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0, 0, 0],
        size=[6.0, 6.0, 0.1],
        rgba=[*floor_rgb, 1.0],
    )
    spec.worldbody.add_light(
        name="calib/sun",
        pos=[1.5, 0, 4.0],
        dir=[0, 0, -1],
        diffuse=[0.4, 0.4, 0.4],
        specular=[0, 0, 0],
        castshadow=False,
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
    )
    _add_mat(spec, target, base_T_layout)
    return spec


@dataclass
class CalibrationRig:
    """The compiled calibration scene with the G1 standing at the origin (base = world).

    ``mounts``: the mounts the scene renders with. Call :meth:`render` for an RGB-D frame;
    :meth:`base_T_cam` gives MuJoCo's ``base_T_cam`` of the rendered camera (the truth).
    """

    target: CalibrationTarget
    mounts: dict[str, CameraMount]
    model: mujoco.MjModel
    data: mujoco.MjData
    robot: RobotState
    sensors: RgbdSensors
    #: The physics plant the robot stands on (None: posed kinematically in the stand pose).
    plant: object | None = None

    def render(self, camera: str) -> Frame:
        """RGB-D frame of ``camera`` (depth metres, NaN where invalid)."""
        return self.sensors.render(self.data, camera, depth=True)

    def base_T_cam(self, camera: str) -> np.ndarray:
        """4x4 TRUE optical frame of the rendered ``camera`` in the base frame (MuJoCo's)."""
        return self.robot.base_T_cam(camera)

    def set_joints(self, joints: Mapping[str, float]) -> None:
        """Pose joints (radians by name; the others keep theirs) of the kinematic robot, e.g.
        the waist for a multi-pose calibration; the feet and pelvis stay where they are."""
        if self.plant is not None:
            raise ConfigError(
                "joints cannot be set under the physics plant (the policy holds them)"
            )
        self.robot.set_joint_positions(joints)

    def joint_positions(self) -> dict[str, float]:
        """The robot's joint pose (radians by joint name) the frames were rendered in."""
        if self.plant is not None:
            return dict(self.plant.body_state().joint_positions)
        return self.robot.joint_positions()

    def body_state(self) -> BodyState:
        """Joint positions and pelvis attitude / height the frames were rendered in (what the
        robot's ``base_T_cam`` needs; kinematic: the pelvis upright at the stand height)."""
        if self.plant is not None:
            return self.plant.body_state()
        return BodyState(joint_positions=self.robot.joint_positions())

    def close(self) -> None:
        """Free the GL contexts."""
        self.sensors.close()

    def __enter__(self) -> CalibrationRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def build_rig(
    mounts: Mapping[str, CameraMount],
    target: CalibrationTarget | None = None,
    *,
    robot_xml=None,
    depth_noise: bool = False,
    seed: int = 0,
    joints: Mapping[str, float] | None = None,
    plant: PlantKind | str = PlantKind.KINEMATIC,
    base_T_layout: np.ndarray | None = None,
) -> CalibrationRig:
    """Compile the calibration scene with the G1 carrying ``mounts`` (the truth it renders).

    A mount whose parent body the robot lacks raises :class:`~traj_vln_mj.errors.ConfigError`
    (listing the bodies). ``joints``: joint positions (radians) other than the stand pose.
    ``plant="physics"``: the G1 stands on its locomotion policy instead (settled, then placed at
    the origin; its pelvis sways and sits lower: see :meth:`CalibrationRig.body_state`).
    ``base_T_layout``: where the mat really lies (see :func:`calibration_spec`).
    """
    target = target or CalibrationTarget()
    try:
        kind = PlantKind(plant)
    except ValueError:
        raise ConfigError(f"unknown plant {plant!r}; use kinematic or physics") from None
    spec = calibration_spec(target, base_T_layout=base_T_layout)
    model = compile_with_robot(spec, dict(mounts), robot_xml=robot_xml)
    physics = None
    if kind is PlantKind.PHYSICS:
        if joints:
            raise ConfigError(
                "joints cannot be set under the physics plant (the policy holds them)"
            )
        model = compile_physics_ready(spec, model, source=str(robot_xml or "the bundled G1"))
    elif kind is not PlantKind.KINEMATIC:
        raise ConfigError(
            f"the calibration rig has no {kind.value!r} plant; use kinematic or physics"
        )
    data = mujoco.MjData(model)
    robot = RobotState(model, data)
    if kind is PlantKind.PHYSICS:
        physics = PhysicsPlant(model, data)
        physics.reset(np.zeros(3))
    else:
        if joints:
            robot.set_joint_positions(joints)
        robot.set_base_pose2d(0.0, 0.0, 0.0)
    sensors = make_sensors(model, dict(mounts), depth_noise=depth_noise, seed=seed)
    return CalibrationRig(
        target=target,
        mounts=dict(mounts),
        model=model,
        data=data,
        robot=robot,
        sensors=sensors,
        plant=physics,
    )
