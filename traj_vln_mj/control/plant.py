"""The simulated plant: realise a base :class:`~traj_vln_mj.control.follower.Twist` kinematically.

Simulation only (a hardware backend replaces it behind the same ``apply(twist, dt)``). Each control
period the commanded twist is integrated into a planar base pose; the move is checked against the
scene's walkable grid (free floor inflated by the robot radius): a move into an obstacle is refused,
or reduced to its sliding component along the obstacle, and counted as a collision, so the robot
never passes through walls or furniture. With the guard off (``footprint``: a
:class:`~traj_vln_mj.control.guard.ContactFootprint`) nothing keeps it off them: a move stops where
the footprint first touches an uninflated obstacle cell (a bump, no sliding), and each contact's
onset time is kept in :attr:`KinematicPlant.contact_times`. The whole-body pose is then solved
with mink: a ``FrameTask`` on the pelvis (at standing height over the new base pose),
``FrameTask``s on both feet (kept on the floor, alternately lifted by a small stepping gait), and a
``PostureTask`` holding the stand posture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from traj_vln_mj.control.base import PlantKind, PlantStep
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.guard import ContactFootprint, ContactLog
from traj_vln_mj.geometry import (
    invert_transform,
    make_transform,
    matrix_to_quat_wxyz,
    rot_x,
    rot_y,
    rot_z,
    transform_points,
    world_T_base_from_pose2d,
    wrap_angle,
)
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.model import body_state_mujoco, write_free_joint

_SLIDE_ANGLES = tuple(math.radians(a) for a in (15, 30, 45, 60, 75, 85))


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    """Whole-body IK settings of the kinematic plant."""

    use_ik: bool = True
    ik_iterations: int = 2
    pelvis_cost: float = 10.0
    foot_cost: float = 4.0
    posture_cost: float = 0.05
    step_height: float = 0.04
    step_length: float = 0.25
    damping: float = 1e-3
    solver: str = "daqp"


class KinematicPlant:
    """Moves the G1's floating base through the world; refuses motion into obstacles.

    Implements :class:`~traj_vln_mj.control.base.SimulatedPlant`: every twist is realised at
    once and exactly, so its odometry is the truth.
    """

    kind = PlantKind.KINEMATIC

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        walkable,
        *,
        stand_qpos: np.ndarray,
        pelvis_height: float = G1.STAND_PELVIS_HEIGHT,
        floor_z: float = 0.0,
        free_joint: str = G1.FREE_JOINT,
        config: PlantConfig | None = None,
        footprint: ContactFootprint | None = None,
    ) -> None:
        self.model = model
        #: The guard off: moves stop at contact with these cells (None: the walkable grid guards).
        self.footprint = footprint
        self.contacts = ContactLog()
        self.data = data
        self.walkable = walkable
        self.config = config or PlantConfig()
        self.pelvis_height = pelvis_height
        self.floor_z = floor_z
        self._stand = np.asarray(stand_qpos, dtype=np.float64).copy()
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, free_joint)
        self._qadr = int(model.jnt_qposadr[jid])
        self._joint_qadr = {
            name: int(model.jnt_qposadr[model.joint(name).id]) for name in G1.JOINT_NAMES
        }
        self._pose = np.zeros(3)
        self._distance = 0.0
        self.collisions = 0
        self._normals: np.ndarray | None = None
        self._configuration = mink.Configuration(model) if self.config.use_ik else None
        self._tasks = self._make_tasks() if self.config.use_ik else []
        self._foot_offsets: dict[str, np.ndarray] = {}
        #: Pelvis (roll, pitch) in radians relative to the yaw-only base frame that the body is
        #: posed with (0, 0: upright); the response plant sets it to sway the torso.
        self.pelvis_roll_pitch: tuple[float, float] = (0.0, 0.0)

    # -- public -----------------------------------------------------------------------------------

    @property
    def pose2d(self) -> np.ndarray:
        """Current base pose (x, y, yaw), world metres / radians."""
        return self._pose.copy()

    @property
    def time(self) -> float:
        """Simulated seconds since :meth:`reset`."""
        return float(self.data.time)

    @property
    def contact_times(self) -> list[float]:
        """Simulated times (s) of the contacts' onsets in this episode (guard off only)."""
        return list(self.contacts.times)

    def odometry(self) -> np.ndarray:
        """The robot's pose estimate (x, y, yaw): exact for this plant."""
        return self._pose.copy()

    def true_pose2d(self) -> np.ndarray:
        """The true base pose (x, y, yaw)."""
        return self._pose.copy()

    def body_state(self) -> BodyState:
        """Joint positions (the IK's) and pelvis attitude / height of the posed body."""
        return body_state_mujoco(self.data, self._qadr, self._joint_qadr, self.floor_z)

    def reset(self, pose2d: np.ndarray) -> None:
        """Place the robot standing at ``pose2d`` (x, y, yaw); simulated time restarts at 0."""
        self._pose = np.asarray(pose2d, dtype=np.float64).copy()
        self.data.time = 0.0
        self._distance = 0.0
        self.collisions = 0
        self.contacts.reset()
        self.data.qpos[:] = self._stand
        self._write_pelvis(self._pose)
        self._forward()
        if self._configuration is not None:
            self._configuration.update(self.data.qpos)
            world_T_base = world_T_base_from_pose2d(*self._pose)
            base_T_world = invert_transform(world_T_base)
            for site in G1.FOOT_SITES:
                sid = self.model.site(site).id
                p = transform_points(base_T_world, self.data.site_xpos[sid][None])[0]
                self._foot_offsets[site] = p

    def stop(self) -> None:
        """Stop now (the kinematic plant holds no command: nothing to drop)."""

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Integrate ``twist`` for ``dt`` seconds (refusing penetration) and pose the body."""
        x, y, yaw = self._pose
        c, s = math.cos(yaw), math.sin(yaw)
        dx = (c * twist.vx - s * twist.vy) * dt
        dy = (s * twist.vx + c * twist.vy) * dt
        new_yaw = yaw + twist.wz * dt
        start = np.array([x, y])
        if self.footprint is not None:
            target, collided = self.footprint.move(start, start + (dx, dy))
        else:
            target, collided = self._allowed_move(start, start + (dx, dy))
        if collided:
            self.collisions += 1
        self._distance += float(np.linalg.norm(target - start)) + 0.15 * abs(twist.wz * dt)
        self._pose = np.array([target[0], target[1], wrap_angle(new_yaw)])
        self._pose_body()
        self.data.time += dt
        if self.footprint is not None:
            self.contacts.update(collided, self.time)
        return PlantStep(self.pose2d, collided)

    def coast(self, dt: float) -> PlantStep:
        """No new command for ``dt`` seconds: a kinematic robot stands (a zero twist)."""
        return self.apply(Twist(), dt)

    # -- internals --------------------------------------------------------------------------------

    def _allowed_move(self, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, bool]:
        """Where a commanded move from ``start`` to ``end`` ends, and whether it hit an obstacle.

        The move is split into sub-steps of at most a quarter grid cell. A sub-step whose segment
        is free is taken; otherwise its sliding component along the obstacle (the sub-step rotated
        by up to 90 degrees either way, shortened by the cosine of the rotation, smallest rotation
        first); the robot stops where no sliding is possible.
        """
        delta = end - start
        length = float(np.linalg.norm(delta))
        if length < 1e-12:
            return end, False
        n = max(1, math.ceil(length / (0.25 * self.walkable.resolution)))
        step = delta / n
        pos = start.copy()
        collided = False
        for _ in range(n):
            if self.walkable.segment_free(pos, pos + step):
                pos = pos + step
                continue
            collided = True
            slide = self._slide(pos, step)
            if slide is None:
                break
            pos = pos + slide
        return pos, collided

    def _slide(self, pos: np.ndarray, step: np.ndarray) -> np.ndarray | None:
        """Sliding component of a blocked sub-step, or None when no motion is possible.

        First the step minus its component into the nearest obstacle (normal from the gradient of
        the free-space distance transform); failing that, the least-rotated free step; failing
        that (wedged on a cell corner), a small move along the normal, away from the obstacle.
        """
        normal = self._normal_at(pos)
        into = float(step @ normal)
        if into < 0:
            slide = step - into * normal
            if np.linalg.norm(slide) > 1e-9 and self.walkable.segment_free(pos, pos + slide):
                return slide
        for angle in _SLIDE_ANGLES:
            for signed in (angle, -angle):
                c, s = math.cos(signed), math.sin(signed)
                slide = c * np.array([c * step[0] - s * step[1], s * step[0] + c * step[1]])
                if slide @ normal >= 0 and self.walkable.segment_free(pos, pos + slide):
                    return slide
        # wedged on a cell corner: give way along the normal (the obstacle pushes back)
        push = 0.5 * float(np.linalg.norm(step)) * normal
        if np.linalg.norm(push) > 1e-9 and self.walkable.segment_free(pos, pos + push):
            return push
        return None

    def _normal_at(self, xy: np.ndarray) -> np.ndarray:
        """Unit vector (world xy) pointing away from the nearest obstacle."""
        if self._normals is None:
            from scipy import ndimage

            dist = ndimage.distance_transform_edt(self.walkable.free)
            gi, gj = np.gradient(dist)  # along rows (y) and columns (x)
            self._normals = np.stack([gj, gi], axis=-1)
        i, j = np.clip(self.walkable.world_to_cell(xy), 0, np.array(self.walkable.shape) - 1)
        n = self._normals[i, j]
        norm = float(np.linalg.norm(n))
        return n / norm if norm > 1e-9 else np.zeros(2)

    def _write_pelvis(self, pose2d: np.ndarray, qpos: np.ndarray | None = None) -> None:
        x, y, yaw = pose2d
        q = self.data.qpos if qpos is None else qpos
        write_free_joint(q, self._qadr, (x, y, self.floor_z + self.pelvis_height), yaw)
        if any(self.pelvis_roll_pitch):
            q[self._qadr + 3 : self._qadr + 7] = matrix_to_quat_wxyz(self._world_R_pelvis(yaw))

    def _world_R_pelvis(self, yaw: float) -> np.ndarray:
        roll, pitch = self.pelvis_roll_pitch
        return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)

    def _forward(self) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def _make_tasks(self) -> list:
        cfg = self.config
        pelvis = mink.FrameTask(
            G1.ROOT_BODY, "body", position_cost=cfg.pelvis_cost, orientation_cost=cfg.pelvis_cost
        )
        feet = [
            mink.FrameTask(
                site, "site", position_cost=cfg.foot_cost, orientation_cost=cfg.foot_cost
            )
            for site in G1.FOOT_SITES
        ]
        posture = mink.PostureTask(self.model, cost=cfg.posture_cost)
        posture.set_target(self._stand)
        self._pelvis_task, self._foot_tasks = pelvis, feet
        return [pelvis, *feet, posture]

    def _pose_body(self) -> None:
        if self._configuration is None:
            self.data.qpos[:] = self._stand
            self._write_pelvis(self._pose)
            self._forward()
            return
        cfg = self.config
        world_T_base = world_T_base_from_pose2d(*self._pose)
        world_T_pelvis = world_T_base.copy()
        world_T_pelvis[2, 3] = self.floor_z + self.pelvis_height
        world_T_pelvis[:3, :3] = self._world_R_pelvis(self._pose[2])
        self._pelvis_task.set_target(mink.SE3.from_matrix(world_T_pelvis))
        phase = 2 * math.pi * self._distance / (2 * cfg.step_length)
        for k, (site, task) in enumerate(zip(G1.FOOT_SITES, self._foot_tasks, strict=True)):
            p = transform_points(world_T_base, self._foot_offsets[site][None])[0]
            p[2] += cfg.step_height * max(0.0, math.sin(phase + k * math.pi))
            task.set_target(mink.SE3.from_matrix(make_transform(rot_z(self._pose[2]), p)))
        # start from the exact pelvis pose; IK then places the legs
        q = self._configuration.q.copy()
        self._write_pelvis(self._pose, q)
        self._configuration.update(q)
        for _ in range(cfg.ik_iterations):
            vel = mink.solve_ik(
                self._configuration, self._tasks, 1.0, solver=cfg.solver, damping=cfg.damping
            )
            self._configuration.integrate_inplace(vel, 1.0)
        self.data.qpos[:] = self._configuration.q
        self._forward()
