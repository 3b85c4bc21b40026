"""A simulated world: a scene with the G1 and its cameras in one compiled MuJoCo model.

A thin stateful wrapper: it composes the scene's ``MjSpec`` with the robot (``attach_robot``),
compiles once, and owns the ``MjData``, the RGB-D sensors and the kinematic plant.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import mujoco
import numpy as np

from traj_vln_mj.control.base import PlantKind, SimulatedPlant
from traj_vln_mj.control.guard import Guard, parse_guard, scene_footprint
from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
from traj_vln_mj.control.plant import KinematicPlant, PlantConfig
from traj_vln_mj.control.response import ResponsePlant
from traj_vln_mj.episode_io import EpisodeIO
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import world_T_base_from_pose2d
from traj_vln_mj.robot import (
    DEFAULT_MOUNTS_PATH,
    CameraMount,
    PinocchioCameras,
    attach_robot,
    load_mounts,
    stand_qpos,
)
from traj_vln_mj.robot.model import world_T_body_mujoco
from traj_vln_mj.robot.physics_model import (
    Box,
    WithUnmappedBoxes,
    add_scene_obstacles,
    compile_physics_ready,
)
from traj_vln_mj.scene.cache_model import cached_model
from traj_vln_mj.sensors import CameraSpec, DepthNoise, MujocoFrames, RgbdSensors

if TYPE_CHECKING:
    from traj_vln_mj.control.physics import PhysicsPlantConfig
    from traj_vln_mj.scene import Scene

#: Absolute near clipping distance (m) of every camera: nearer geometry is not rendered.
NEAR_CLIP_M = 0.02


@dataclass
class World:
    """Scene + robot + sensors + plant, compiled once.

    The episode loop does not reach into it: :meth:`episode_io` hands the loop the plant (a
    :class:`~traj_vln_mj.control.base.Plant`), the frame source (a
    :class:`~traj_vln_mj.sensors.FrameSource`) and the robot's camera model.
    """

    scene: Scene
    mounts: dict[str, CameraMount]
    model: mujoco.MjModel
    data: mujoco.MjData
    sensors: RgbdSensors
    #: The simulated plant (kinematic, response or physics; each knows its floor height).
    plant: SimulatedPlant
    robot_xml: str | Path | None = None
    #: Boxes ``(x, y, half_x, half_y)`` (world m) the robot's body meets, unknown to the scene's
    #: walkable grid (``build_world(unmapped_boxes=...)``).
    unmapped_boxes: tuple[Box, ...] = ()
    #: camera models by what they depend on (each mount's parent and parent_T_camlink)
    _cameras: dict[tuple, PinocchioCameras] = field(default_factory=dict, repr=False)

    @property
    def frames(self) -> MujocoFrames:
        """The frame source: RGB-D frames rendered at the plant's current state, carrying the
        plant's estimated body state and odometry at capture."""
        plant = self.plant
        body = getattr(plant, "capture_body_state", plant.body_state)
        return MujocoFrames(self.sensors, self.data, lambda: (body(), plant.odometry()))

    def world_T_body(self, body: str) -> np.ndarray:
        """TRUE pose of a body in the world (after the plant posed the robot)."""
        return world_T_body_mujoco(self.data, self.model.body(body).id)

    def world_T_base(self) -> np.ndarray:
        """The TRUE base frame: on the floor under the pelvis, yaw only."""
        floor_z = float(getattr(self.plant, "floor_z", 0.0))
        x, y, yaw = (float(v) for v in self.plant.true_pose2d())
        return world_T_base_from_pose2d(x, y, yaw, floor_z)

    def cameras(self, mounts: dict[str, CameraMount] | None = None) -> PinocchioCameras:
        """The robot's camera model for ``mounts`` (default: the true mounts), built once."""
        mounts = mounts or self.mounts
        key = tuple(
            (name, m.parent, np.asarray(m.parent_T_camlink, dtype=np.float64).tobytes())
            for name, m in sorted(mounts.items())
        )
        if key not in self._cameras:
            self._cameras[key] = PinocchioCameras(self.robot_xml, mounts=mounts)
        return self._cameras[key]

    def base_T_cam(self, camera: str, mounts: dict[str, CameraMount] | None = None) -> np.ndarray:
        """Optical frame of ``camera`` in the base frame as the robot computes it (the one
        ``base_T_cam``: joint states and pelvis attitude of the plant, and ``mounts``; with the
        robot's BELIEVED mounts this is what the real robot computes; by default the true ones).
        """
        return self.cameras(mounts).base_T_cam(camera, self.plant.body_state())

    def episode_io(self, believed_mounts: dict[str, CameraMount] | None = None) -> EpisodeIO:
        """What the episode loop drives: plant, frames, and the robot's (believed) cameras
        (``believed_mounts``: the mounts the robot believes; None: the true ones)."""
        mounts = believed_mounts or self.mounts
        return EpisodeIO(
            plant=self.plant,
            frames=self.frames,
            cameras=self.cameras(mounts),
            mounts=mounts,
            believed=believed_mounts is not None,
            scene=self.scene,
            reseed=self.sensors.reseed,
        )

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


#: What a world builder makes: the compiled model, its data and the plant.
WorldParts = tuple[mujoco.MjModel, mujoco.MjData, SimulatedPlant]


def _kinematic_world(
    scene: Scene,
    mounts: dict[str, CameraMount],
    robot_xml: str | Path | None,
    config: Any,
    guard: Guard = Guard.ON,
    boxes: tuple[Box, ...] = (),
) -> tuple[mujoco.MjModel, mujoco.MjData, KinematicPlant]:

    model = cached_model(
        scene,
        mounts,
        lambda: compile_with_robot(scene.make_spec(), mounts, robot_xml=robot_xml),
        robot_xml=robot_xml,
        variant=PlantKind.KINEMATIC.value,
    )
    data = mujoco.MjData(model)
    kin = KinematicPlant(
        model,
        data,
        scene.walkable,
        stand_qpos=stand_qpos(model),
        floor_z=float(getattr(scene, "floor_z", 0.0)),
        config=config,
        footprint=_footprint(scene, guard, boxes),
    )
    return model, data, kin


def _footprint(scene: Scene, guard: Guard, boxes: tuple[Box, ...] = ()) -> Any:
    """The guard off: the scene's uninflated obstacle cells and ``boxes`` the footprint stops at
    (else None)."""
    if guard is Guard.ON:
        if boxes:
            raise ConfigError(
                "unmapped boxes on the kinematic or response plant need the guard off (--guard off)"
            )
        return None

    return scene_footprint(WithUnmappedBoxes(scene, boxes))


def _physics_world(
    scene: Scene,
    mounts: dict[str, CameraMount],
    robot_xml: str | Path | None,
    config: Any,
    guard: Guard = Guard.ON,
    boxes: tuple[Box, ...] = (),
) -> WorldParts:
    """The scene with obstacle collision boxes (``boxes`` among them) and the physics-ready G1 on
    its policy (the guard off: no walkable-grid second line)."""
    if guard is Guard.OFF:
        config = replace(config or PhysicsPlantConfig(), grid_guard=False)

    spec = scene.make_spec()
    add_scene_obstacles(spec, WithUnmappedBoxes(scene, boxes))
    model = compile_with_robot(spec, mounts, robot_xml=robot_xml)
    physics = config.physics if config is not None else None
    source = str(robot_xml or "the bundled G1")
    model = compile_physics_ready(spec, model, physics, source=source)
    data = mujoco.MjData(model)
    floor_z = float(getattr(scene, "floor_z", 0.0))
    return model, data, PhysicsPlant(model, data, scene.walkable, floor_z=floor_z, config=config)


def _response_world(
    scene: Scene,
    mounts: dict[str, CameraMount],
    robot_xml: str | Path | None,
    config: Any,
    guard: Guard = Guard.ON,
    boxes: tuple[Box, ...] = (),
) -> WorldParts:
    """The kinematic world behind the locomotion controller's response (``config``: a
    :class:`~traj_vln_mj.control.response.ResponseProfile`, default the shipped one)."""

    model, data, kin = _kinematic_world(scene, mounts, robot_xml, None, guard, boxes)
    # a SimulatedPlant at run time; its read-only properties do not match the protocol's
    # attributes for mypy
    return model, data, cast(SimulatedPlant, ResponsePlant(kin, config))


#: How :func:`build_world` builds the model, data and plant of each plant kind it simulates.
_WORLD_BUILDERS = {
    PlantKind.KINEMATIC: _kinematic_world,
    PlantKind.PHYSICS: _physics_world,
    PlantKind.RESPONSE: _response_world,
}


def build_world(
    scene: Scene,
    *,
    mounts: dict[str, CameraMount] | None = None,
    mounts_path: str | Path | None = None,
    robot_xml: str | Path | None = None,
    depth_noise: bool = False,
    seed: int = 0,
    plant: PlantKind | str = PlantKind.KINEMATIC,
    plant_config: PlantConfig | PhysicsPlantConfig | None = None,
    guard: Guard | str = Guard.ON,
    unmapped_boxes: tuple[Box, ...] = (),
) -> World:
    """Compile ``scene`` with the G1 and the camera mounts (default ``assets/g1/mounts.toml``).

    ``plant``: ``kinematic`` (mink poses the body, the walkable grid refuses motion; tuned by a
    :class:`~traj_vln_mj.control.plant.PlantConfig`) or ``physics`` (the G1 walks in MuJoCo on
    its locomotion policy; the scene gets collision boxes; tuned by a
    :class:`~traj_vln_mj.control.physics.PhysicsPlantConfig`) as ``plant_config``.
    ``guard``: ``on`` (the simulation keeps the robot off obstacles before contact) or ``off``
    (contact happens: :mod:`traj_vln_mj.control.guard`).
    ``unmapped_boxes``: obstacles ``(x, y, half_x, half_y)`` (world m) the robot's body meets but
    the scene's walkable grid does not hold (:class:`~traj_vln_mj.robot.physics_model.
    WithUnmappedBoxes`): the physics world's collision boxes, the kinematic and response plants'
    contact footprint (those need the guard off).
    """
    try:
        kind = PlantKind(plant)
        builder = _WORLD_BUILDERS[kind]
    except (ValueError, KeyError):
        known = ", ".join(k.value for k in _WORLD_BUILDERS)
        raise ConfigError(f"plant {plant!r} cannot be simulated here; use one of {known}") from None
    mounts = mounts or load_mounts(mounts_path or DEFAULT_MOUNTS_PATH)
    model, data, the_plant = builder(
        scene, mounts, robot_xml, plant_config, parse_guard(guard), tuple(unmapped_boxes)
    )
    sensors = make_sensors(model, mounts, depth_noise=depth_noise, seed=seed)
    return World(
        scene=scene,
        mounts=mounts,
        model=model,
        data=data,
        sensors=sensors,
        plant=the_plant,
        robot_xml=robot_xml,
        unmapped_boxes=tuple(unmapped_boxes),
    )
