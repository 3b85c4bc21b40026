"""A simulated world: a scene with the G1 and its cameras in one compiled MuJoCo model.

A thin stateful wrapper: it composes the scene's ``MjSpec`` with the robot (``attach_robot``),
compiles once, and owns the ``MjData``, the RGB-D sensors and the kinematic plant.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from traj_vln_mj.control.plant import KinematicPlant, PlantConfig
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    invert_transform,
    world_T_base_from_pose2d,
)
from traj_vln_mj.robot import (
    DEFAULT_MOUNTS_PATH,
    CameraMount,
    attach_robot,
    load_mounts,
    stand_qpos,
)
from traj_vln_mj.robot.model import world_T_body_mujoco
from traj_vln_mj.sensors import CameraSpec, DepthNoise, RgbdSensors

#: Absolute near clipping distance (m) of every camera: nearer geometry is not rendered.
NEAR_CLIP_M = 0.02


@dataclass
class World:
    """Scene + robot + sensors + plant, compiled once."""

    scene: object
    mounts: dict[str, CameraMount]
    model: mujoco.MjModel
    data: mujoco.MjData
    sensors: RgbdSensors
    plant: KinematicPlant

    def world_T_body(self, body: str) -> np.ndarray:
        """Pose of a body in the world (after the plant posed the robot)."""
        return world_T_body_mujoco(self.data, self.model.body(body).id)

    def world_T_base(self) -> np.ndarray:
        """The base frame: on the floor under the pelvis, yaw only (the plant's base pose)."""
        out = world_T_base_from_pose2d(*self.plant.pose2d)
        out[2, 3] = self.plant.floor_z
        return out

    def base_T_cam(self, camera: str, mounts: dict[str, CameraMount] | None = None) -> np.ndarray:
        """Optical frame of ``camera`` in the base frame, from the joint state and a mount config.

        With ``mounts`` = the robot's BELIEVED mounts this is what the real robot computes (forward
        kinematics to the parent body, then the configured mount); by default the true mounts.
        """
        mount = (mounts or self.mounts)[camera]
        world_T_cam = self.world_T_body(mount.parent) @ mount.parent_T_camlink @ CAMLINK_T_CAM
        return invert_transform(self.world_T_base()) @ world_T_cam

    def close(self) -> None:
        """Free renderers."""
        self.sensors.close()


def compile_with_robot(
    spec: mujoco.MjSpec, mounts: dict[str, CameraMount], *, robot_xml: str | Path | None = None
) -> mujoco.MjModel:
    """Attach the G1 with ``mounts`` to a world spec and compile it for off-screen RGB-D.

    The off-screen buffer is made large enough for every camera, and the near clipping plane is
    set to :data:`NEAR_CLIP_M` metres (MuJoCo's ``znear`` is a fraction of the model extent).
    """
    attach_robot(spec, mounts, robot_xml=robot_xml)
    width = max(m.intrinsics.width for m in mounts.values())
    height = max(m.intrinsics.height for m in mounts.values())
    spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), width)
    spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), height)
    model = spec.compile()
    model.vis.map.znear = NEAR_CLIP_M / max(model.stat.extent, 1e-6)
    return model


def make_sensors(
    model: mujoco.MjModel,
    mounts: dict[str, CameraMount],
    *,
    depth_noise: bool = False,
    seed: int = 0,
) -> RgbdSensors:
    """RGB-D sensors for every mounted camera, with its intrinsics and depth range."""
    noise = DepthNoise() if depth_noise else None
    cams = {
        name: CameraSpec(
            name=name,
            intrinsics=m.intrinsics,
            depth_min=m.depth_min,
            depth_max=m.depth_max,
            noise=noise,
        )
        for name, m in mounts.items()
    }
    return RgbdSensors(model, cams, seed=seed)


def build_world(
    scene,
    *,
    mounts: dict[str, CameraMount] | None = None,
    mounts_path: str | Path | None = None,
    robot_xml: str | Path | None = None,
    depth_noise: bool = False,
    seed: int = 0,
    plant: PlantConfig | None = None,
) -> World:
    """Compile ``scene`` with the G1 and the camera mounts (default ``assets/g1/mounts.toml``)."""
    mounts = mounts or load_mounts(mounts_path or DEFAULT_MOUNTS_PATH)
    model = compile_with_robot(scene.make_spec(), mounts, robot_xml=robot_xml)
    data = mujoco.MjData(model)
    sensors = make_sensors(model, mounts, depth_noise=depth_noise, seed=seed)
    kin = KinematicPlant(
        model,
        data,
        scene.walkable,
        stand_qpos=stand_qpos(model),
        floor_z=float(getattr(scene, "floor_z", 0.0)),
        config=plant,
    )
    return World(scene=scene, mounts=mounts, model=model, data=data, sensors=sensors, plant=kin)
