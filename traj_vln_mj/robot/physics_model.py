"""The G1 as a physics model: motors, armature, damping and the world's simulation settings.

The kinematic world (:func:`traj_vln_mj.world.compile_with_robot`) only needs bodies, joints and
cameras. Walking under a torque-level policy also needs (measured, ``shared/reference/facts.md``):

- 29 ``<motor>`` actuators, one per joint (named as the joint), ``ctrlrange`` = the joint's effort
  limit (:data:`EFFORT_LIMITS_NM`), so ``data.ctrl`` is the joint torque in N m;
- the reflected rotor inertia of each joint as its armature (:data:`ARMATURE_KGM2`; with armature
  0 the policy falls) and joint damping / friction loss 0 (the policy's PD provides the damping);
- the simulation timestep on the WORLD spec (``attach_robot`` puts the robot into the scene's
  spec, so the robot file's ``<option>`` does not apply): 0.005 s, 4 physics steps per 50 Hz policy
  step (0.01 s makes it fall);
- a floor with MuJoCo's default sliding friction 1.0 (0.3 makes it fall);
- feet that collide and bodies with mass (checked: :func:`check_physics_spec`).

:func:`make_physics_ready` writes all of that into a world spec that already holds the robot;
:func:`add_obstacle_boxes` gives the physics scene collision geometry where the walkable grid saw
obstacles (scene meshes are visual-only); :class:`WithUnmappedBoxes` adds boxes the grid does not
know. Units: N m, kg m^2, s, metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Final, Protocol

import mujoco
import numpy as np

from traj_vln_mj.errors import ConfigError, RobotModelError
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.model import check_robot_spec


def _per_joint(values: Mapping[str, float]) -> MappingProxyType:
    """Expand ``{joint-name-stem: value}`` to the 29 official joint names (sides expanded)."""
    out = {}
    for joint in G1.JOINT_NAMES:
        stem = joint.removeprefix("left_").removeprefix("right_").removesuffix("_joint")
        out[joint] = float(values[stem])
    return MappingProxyType(out)


#: Peak joint torques (N m) of the G1 29-DoF (official description; facts.md).
EFFORT_LIMITS_NM: Final = _per_joint(
    {
        "hip_pitch": 88.0,
        "hip_roll": 139.0,
        "hip_yaw": 88.0,
        "knee": 139.0,
        "ankle_pitch": 50.0,
        "ankle_roll": 50.0,
        "waist_yaw": 88.0,
        "waist_roll": 50.0,
        "waist_pitch": 50.0,
        "shoulder_pitch": 25.0,
        "shoulder_roll": 25.0,
        "shoulder_yaw": 25.0,
        "elbow": 25.0,
        "wrist_roll": 25.0,
        "wrist_pitch": 5.0,
        "wrist_yaw": 5.0,
    }
)

_ARMATURE_5020 = 0.003609725  # shoulders, elbow, wrist roll
_ARMATURE_7520_14 = 0.01017752  # hip pitch / yaw, waist yaw
_ARMATURE_7520_22 = 0.025101925  # hip roll, knee
_ARMATURE_4010 = 0.00425  # wrist pitch / yaw
_ARMATURE_ANKLE = 0.00721945  # ankles, waist roll / pitch (two 5020 motors)

#: Reflected rotor inertia (kg m^2) per joint: mjlab's G1 reflected inertias = holosoma's config.
ARMATURE_KGM2: Final = _per_joint(
    {
        "hip_pitch": _ARMATURE_7520_14,
        "hip_roll": _ARMATURE_7520_22,
        "hip_yaw": _ARMATURE_7520_14,
        "knee": _ARMATURE_7520_22,
        "ankle_pitch": _ARMATURE_ANKLE,
        "ankle_roll": _ARMATURE_ANKLE,
        "waist_yaw": _ARMATURE_7520_14,
        "waist_roll": _ARMATURE_ANKLE,
        "waist_pitch": _ARMATURE_ANKLE,
        "shoulder_pitch": _ARMATURE_5020,
        "shoulder_roll": _ARMATURE_5020,
        "shoulder_yaw": _ARMATURE_5020,
        "elbow": _ARMATURE_5020,
        "wrist_roll": _ARMATURE_5020,
        "wrist_pitch": _ARMATURE_4010,
        "wrist_yaw": _ARMATURE_4010,
    }
)

#: The bodies whose collision geoms are the feet (contacts of other robot geoms are collisions).
FOOT_BODIES: Final = ("left_ankle_roll_link", "right_ankle_roll_link")
#: Name prefix of the obstacle collision boxes added by :func:`add_obstacle_boxes`.
OBSTACLE_PREFIX: Final = "obstacle/"
#: Geom group of the obstacle boxes (3 = collision, not rendered by the cameras).
OBSTACLE_GROUP: Final = 3


@dataclass(frozen=True, kw_only=True)
class PhysicsConfig:
    """Simulation settings of the physics world.

    ``timestep``: s per physics step; ``decimation``: physics steps per policy step (the policy runs
    at ``1 / (timestep * decimation)`` Hz); ``floor_friction``: sliding friction of the floor plane.
    """

    timestep: float = 0.005
    decimation: int = 4
    floor_friction: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.timestep <= 0.005:
            raise ConfigError(
                f"physics timestep {self.timestep} s is not in (0, 0.005] s (0.01 s makes the G1 "
                "fall)"
            )
        if self.decimation < 1:
            raise ConfigError(f"physics decimation must be >= 1, got {self.decimation}")
        if self.floor_friction <= 0.5:
            raise ConfigError(
                f"floor friction {self.floor_friction} is too low for walking (give > 0.5; "
                "MuJoCo's default is 1.0)"
            )

    @property
    def control_dt(self) -> float:
        """Seconds per policy step."""
        return self.timestep * self.decimation


def _collides(geom: mujoco.MjsGeom) -> bool:
    return bool(geom.contype or geom.conaffinity)


def check_physics_spec(spec: mujoco.MjSpec, source: str = "<spec>", *, prefix: str = "") -> None:
    """Raise :class:`RobotModelError` saying why ``spec``'s G1 cannot be simulated.

    Needed beyond :func:`~traj_vln_mj.robot.model.check_robot_spec` (names): collision geoms on
    both feet (:data:`FOOT_BODIES`) and, on every G1 body, mass from an explicit ``<inertial>`` or
    from a geom with density or mass. ``prefix``: the attach prefix of the robot in ``spec``.
    """
    if not prefix:
        check_robot_spec(spec, source)
    problems = []
    for name in FOOT_BODIES:
        body = spec.body(prefix + name)
        if body is not None and not any(_collides(g) for g in body.geoms):
            problems.append(f"body {name!r} has no collision geom (the feet must touch the floor)")
    massless = []
    for name in G1.BODY_NAMES:
        body = spec.body(prefix + name)
        if body is None:
            continue
        explicit = bool(body.explicitinertial) and float(body.mass) > 0.0
        from_geoms = any(float(g.mass) > 0 or float(g.density) > 0 for g in body.geoms)
        if not (explicit or from_geoms):
            massless.append(name)
    if massless:
        problems.append(f"bodies without mass (no <inertial>): {', '.join(massless)}")
    if problems:
        raise RobotModelError(f"robot MJCF {source} cannot be simulated: " + "; ".join(problems))


def make_physics_ready(
    spec: mujoco.MjSpec,
    config: PhysicsConfig | None = None,
    *,
    prefix: str = "",
    source: str = "<spec>",
    floor_geom: str = "floor",
) -> None:
    """Give a world spec holding the G1 (attached with ``prefix``) what walking physics needs.

    In place: per joint armature :data:`ARMATURE_KGM2`, damping and friction loss 0, a ``<motor>``
    actuator named as the joint with ``ctrlrange`` = ``±`` :data:`EFFORT_LIMITS_NM` (actuators the
    robot MJCF brought for these joints are replaced); the world's timestep; the sliding friction
    of geom ``floor_geom`` (when the spec has it). Raises :class:`RobotModelError` (see
    :func:`check_physics_spec`).
    """
    cfg = config or PhysicsConfig()
    check_physics_spec(spec, source, prefix=prefix)
    targets = {prefix + j for j in G1.JOINT_NAMES}
    for actuator in list(spec.actuators):
        if actuator.target in targets:
            spec.delete(actuator)
    for joint in G1.JOINT_NAMES:
        js = spec.joint(prefix + joint)
        js.armature = ARMATURE_KGM2[joint]
        js.damping = np.zeros_like(np.asarray(js.damping, dtype=np.float64))
        js.frictionloss = 0.0
        limit = EFFORT_LIMITS_NM[joint]
        spec.add_actuator(
            name=prefix + joint,
            target=prefix + joint,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=[-limit, limit],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
        )
    spec.option.timestep = cfg.timestep
    floor = spec.geom(floor_geom)
    if floor is not None:
        friction = np.array(floor.friction, dtype=np.float64)
        friction[0] = cfg.floor_friction
        floor.friction = friction


def obstacle_rectangles(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the True cells of a bool (H, W) mask with disjoint rectangles.

    Greedy: each row's runs of True cells are extended downward while the rows below have the
    same run. Returns ``(row0, col0, rows, cols)`` per rectangle; their union is exactly the mask.
    """
    todo = np.asarray(mask, bool).copy()
    out = []
    h, w = todo.shape
    for i in range(h):
        j = 0
        while j < w:
            if not todo[i, j]:
                j += 1
                continue
            j1 = j
            while j1 < w and todo[i, j1]:
                j1 += 1
            i1 = i + 1
            while i1 < h and todo[i1, j:j1].all():
                i1 += 1
            todo[i:i1, j:j1] = False
            out.append((i, j, i1 - i, j1 - j))
            j = j1
    return out


def add_obstacle_boxes(
    spec: mujoco.MjSpec,
    blocked: np.ndarray,
    *,
    origin_xy: np.ndarray,
    resolution: float,
    z_range: tuple[float, float],
) -> int:
    """Add static collision boxes covering the ``blocked`` cells of an occupancy grid.

    ``blocked``: bool (H, W), rows along world +y, columns along +x, cell (i, j) centred at
    ``origin_xy + (j, i) * resolution`` (the :class:`~traj_vln_mj.scene.walkable.WalkableGrid`
    convention); ``z_range``: world z (m) the boxes span. The boxes are geoms ``obstacle/<k>`` in
    group :data:`OBSTACLE_GROUP` (not rendered), colliding with the robot. Returns their count.
    """
    lo, hi = float(z_range[0]), float(z_range[1])
    if not hi > lo:
        raise ConfigError(f"obstacle z range {z_range} is empty (give low < high, metres)")
    origin = np.asarray(origin_xy, dtype=np.float64)
    rects = obstacle_rectangles(blocked)
    for k, (i, j, rows, cols) in enumerate(rects):
        cx = origin[0] + (j + (cols - 1) / 2.0) * resolution
        cy = origin[1] + (i + (rows - 1) / 2.0) * resolution
        spec.worldbody.add_geom(
            name=f"{OBSTACLE_PREFIX}{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[cx, cy, (lo + hi) / 2.0],
            size=[cols * resolution / 2.0, rows * resolution / 2.0, (hi - lo) / 2.0],
            group=OBSTACLE_GROUP,
            contype=1,
            conaffinity=1,
            rgba=[0.8, 0.3, 0.2, 0.4],
        )
    return len(rects)


class ObstacleScene(Protocol):
    """What :func:`add_scene_obstacles` reads of a scene (:class:`traj_vln_mj.scene.Scene`)."""

    @property
    def walkable(self) -> Any:
        """The walkable grid (``origin`` world xy m, ``resolution`` m per cell)."""

    def obstacle_cells(self) -> tuple[np.ndarray, tuple[float, float]]:
        """Blocked cells before inflation (H, W) bool and the height band (world z, m)."""


#: An unmapped box: ``(x, y, half_x, half_y)``, axis-aligned in the world, metres.
Box = tuple[float, float, float, float]


def box_cells(
    shape: tuple[int, int], *, origin_xy: np.ndarray, resolution: float, boxes: tuple[Box, ...]
) -> np.ndarray:
    """Bool ``shape`` (H, W) mask of the grid cells (the :func:`add_obstacle_boxes` convention)
    whose centre lies inside one of ``boxes`` (edges included)."""
    h, w = shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    cx = float(origin_xy[0]) + jj * resolution
    cy = float(origin_xy[1]) + ii * resolution
    out = np.zeros((h, w), dtype=bool)
    for x, y, hx, hy in boxes:
        out |= (np.abs(cx - x) <= hx + 1e-9) & (np.abs(cy - y) <= hy + 1e-9)
    return out


@dataclass(frozen=True)
class WithUnmappedBoxes:
    """``scene`` with ``boxes`` in its obstacle cells but NOT in its walkable grid: an obstacle
    the robot's body meets (the physics world's collision boxes, the guard-off contact footprint
    of the kinematic and response plants) that the map the planner and the metrics read does not
    hold (the fault suite's ``blocked``). An :class:`ObstacleScene`."""

    scene: ObstacleScene
    boxes: tuple[Box, ...]

    @property
    def walkable(self) -> Any:
        """The scene's walkable grid, unchanged."""
        return self.scene.walkable

    def obstacle_cells(self) -> tuple[np.ndarray, tuple[float, float]]:
        """The scene's blocked cells with the boxes' cells set, and its height band."""
        blocked, band = self.scene.obstacle_cells()
        grid = self.scene.walkable
        inside = box_cells(
            blocked.shape, origin_xy=grid.origin, resolution=grid.resolution, boxes=self.boxes
        )
        return np.asarray(blocked, dtype=bool) | inside, band


def add_scene_obstacles(spec: mujoco.MjSpec, scene: ObstacleScene) -> int:
    """Give ``spec`` (the scene's world spec) collision boxes where ``scene``'s geometry blocks the
    robot's height band (``scene.obstacle_cells()``, :func:`add_obstacle_boxes`); the scene
    meshes themselves stay visual-only. Returns the number of boxes."""
    blocked, band = scene.obstacle_cells()
    grid = scene.walkable
    return add_obstacle_boxes(
        spec, blocked, origin_xy=grid.origin, resolution=grid.resolution, z_range=band
    )


def compile_physics_ready(
    spec: mujoco.MjSpec,
    kinematic_model: mujoco.MjModel | None = None,
    config: PhysicsConfig | None = None,
    *,
    prefix: str = "",
    source: str = "<spec>",
) -> mujoco.MjModel:
    """:func:`make_physics_ready` on a world spec holding the robot, then compile it.

    ``kinematic_model``: the model compiled from the same spec before (e.g. by
    :func:`traj_vln_mj.world.compile_with_robot`); its visual settings (near clip) carry over.
    """
    make_physics_ready(spec, config, prefix=prefix, source=source)
    try:
        model = spec.compile()
    except Exception as err:  # mujoco raises ValueError with the compiler's message
        raise RobotModelError(f"robot MJCF {source} does not compile for physics: {err}") from None
    if kinematic_model is not None:
        model.vis.map.znear = kinematic_model.vis.map.znear
        model.vis.map.zfar = kinematic_model.vis.map.zfar
    return model


__all__ = [
    "Box",
    "WithUnmappedBoxes",
    "add_scene_obstacles",
    "box_cells",
    "compile_physics_ready",
    "ObstacleScene",
    "ARMATURE_KGM2",
    "EFFORT_LIMITS_NM",
    "FOOT_BODIES",
    "OBSTACLE_GROUP",
    "OBSTACLE_PREFIX",
    "PhysicsConfig",
    "add_obstacle_boxes",
    "check_physics_spec",
    "make_physics_ready",
    "obstacle_rectangles",
]
