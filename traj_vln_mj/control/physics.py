"""The physics plant: the G1 walking in MuJoCo under its pretrained velocity policy.

:class:`PhysicsPlant` implements :class:`~traj_vln_mj.control.base.SimulatedPlant` on a model built
with :func:`traj_vln_mj.robot.physics_model.make_physics_ready`. Each control period the commanded
twist becomes the policy's velocity command; the policy runs at 50 Hz, the simulation at 200 Hz
with the PD torques recomputed every physics step (:mod:`traj_vln_mj.control.locomotion`). Tracking
error, sway and falls are whatever the simulated robot does.

- ``reset(pose2d)``: the robot is placed at the policy's default pose with its soles on the floor,
  heading ``yaw``, then stands under a zero command for ``settle_s`` seconds; time restarts at 0.
- Odometry: the true pelvis pose projected to the floor, drifting
  (:class:`~traj_vln_mj.control.odometry.OdometryDrift`, ``PhysicsPlantConfig.odometry``, by
  default the G1 profile's ``[odometry]`` in ``assets/g1/response.toml``; rates 0: the truth).
  ``body_state()``: joint positions, pelvis roll / pitch relative to its yaw-only frame,
  pelvis height above the floor (what the IMU and joint encoders give).
- Collisions: a control period is a collision when a non-foot robot geom touched scene geometry
  (the floor, the obstacle boxes of :func:`~traj_vln_mj.robot.physics_model.add_obstacle_boxes`)
  or, second line, when the walkable grid refused part of the command: a commanded move that would
  leave the free (inflated) grid loses its component toward the nearest obstacle.
- Command front end (Unitree's controller in front of the policy,
  :class:`~traj_vln_mj.control.front_end.CommandFrontEnd`, ``PhysicsPlantConfig.front_end``, by
  default the G1 profile's ``[command]``): each ``apply`` is a ``SetVelocity`` valid
  ``command_duration_s``; dead band, speed limits and the latency the policy lacks are applied
  before the policy sees it. ``front_end=None``: the bare policy holds the last twist.
- Guard off (``grid_guard=False``): nothing stops the robot before contact; contacts (onsets of a
  robot geom touching an obstacle box) are kept in :attr:`PhysicsPlant.contact_times`.
- Falls: pelvis below ``fall_height`` above the floor or torso tilted more than ``fall_tilt_deg``
  from upright sets ``PlantStep.fell`` (and :attr:`PhysicsPlant.fell` for the rest of the episode).

Frames: world z up, metres, radians; the twist is in the base frame (x forward, y left).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import mujoco
import numpy as np

from traj_vln_mj.control.base import BodyState, PlantKind, PlantStep
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.front_end import CommandFrontEnd
from traj_vln_mj.control.guard import ContactLog
from traj_vln_mj.control.locomotion import LocomotionConfig, LocomotionController, OnnxPolicy
from traj_vln_mj.control.odometry import OdometryDrift, OdometryDriftConfig
from traj_vln_mj.control.response import load_response_profile, shipped_odometry_drift
from traj_vln_mj.control.sensing import BodyEstimator, SensorTiming
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import rot_z, wrap_angle
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.model import body_state_mujoco, write_free_joint
from traj_vln_mj.robot.physics_model import FOOT_BODIES, OBSTACLE_PREFIX, PhysicsConfig

if TYPE_CHECKING:
    from traj_vln_mj.control.response import CommandResponse


@dataclass(frozen=True, kw_only=True)
class PhysicsPlantConfig:
    """Settings of the physics plant.

    ``settle_s``: seconds of standing after :meth:`PhysicsPlant.reset`; ``fall_height``: m of the
    pelvis above the floor below which the robot has fallen; ``fall_tilt_deg``: torso tilt from
    upright beyond which it has fallen; ``grid_guard``: apply the walkable-grid second line.
    """

    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    locomotion: LocomotionConfig = field(default_factory=LocomotionConfig)
    settle_s: float = 1.0
    fall_height: float = 0.45
    fall_tilt_deg: float = 45.0
    grid_guard: bool = True
    #: Seconds of commanded motion the grid guard looks ahead (the walking body's stopping time).
    guard_lookahead_s: float = 0.5
    #: Height (m) of the lowest sole point above the floor when the robot is placed.
    drop_height: float = 0.002
    #: Validity (s) of one ``apply`` command when no new one follows (the SDK base re-sends
    #: every period with 0.25 s): :meth:`PhysicsPlant.coast` runs it out, then commands zero.
    command_duration_s: float = 0.25
    #: Odometry drift (default: the shipped G1 profile's; all rates 0 gives the truth).
    odometry: OdometryDriftConfig = field(default_factory=lambda: _shipped_drift())
    #: Unitree's command handling in front of the policy (default: the shipped G1 profile's
    #: ``[command]``; None: the bare policy, which holds the last twist).
    front_end: CommandResponse | None = field(default_factory=lambda: _shipped_command())
    #: IMU / joint-state latency and noise, camera-IMU offset (default: the G1 profile's
    #: ``[sensing]``; all 0: ``body_state()`` is the truth).
    sensing: SensorTiming = field(default_factory=lambda: _shipped_sensing())

    def __post_init__(self) -> None:
        dt = self.physics.control_dt
        if abs(dt - self.locomotion.policy_dt) > 1e-9:
            raise ConfigError(
                f"physics timestep x decimation = {dt} s but the policy runs every "
                f"{self.locomotion.policy_dt} s; make them equal (0.005 x 4 = 0.02)"
            )
        if self.settle_s < 0:
            raise ConfigError(f"settle_s must be >= 0, got {self.settle_s}")


def _shipped_drift() -> OdometryDriftConfig:
    return shipped_odometry_drift()


def _shipped_command() -> CommandResponse:
    return load_response_profile().command


def _shipped_sensing() -> SensorTiming:
    return load_response_profile().sensing


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
    out = []
    for b in range(model.nbody):
        k = b
        while k > 0 and k != root:
            k = int(model.body_parentid[k])
        if k == root:
            out.append(b)
    return out


class PhysicsPlant:
    """The G1 on its velocity policy in a physics world (a :class:`SimulatedPlant`).

    ``model`` / ``data``: a compiled world with the physics-ready robot (attached with ``prefix``);
    ``walkable``: the scene's walkable grid for the second-line check (or None); ``policy``: an
    :class:`~traj_vln_mj.control.locomotion.OnnxPolicy` (loaded from the config when None).
    """

    kind = PlantKind.PHYSICS

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        walkable=None,
        *,
        floor_z: float = 0.0,
        config: PhysicsPlantConfig | None = None,
        policy=None,
        prefix: str = "",
    ) -> None:
        self.config = config or PhysicsPlantConfig()
        if abs(model.opt.timestep - self.config.physics.timestep) > 1e-12:
            raise ConfigError(
                f"model timestep {model.opt.timestep} s differs from the plant's "
                f"{self.config.physics.timestep} s; build it with make_physics_ready"
            )
        self.model = model
        self.data = data
        self.walkable = walkable
        self.floor_z = float(floor_z)
        self.controller = LocomotionController(
            model,
            policy if policy is not None else OnnxPolicy(self.config.locomotion.policy),
            config=self.config.locomotion,
            prefix=prefix,
        )
        self._pelvis = model.body(prefix + G1.ROOT_BODY).id
        self._torso = model.body(prefix + G1.TORSO_BODY).id
        self._free_q = self.controller.free_qpos_address
        robot = set(_subtree(model, self._pelvis))
        feet = set()
        for name in FOOT_BODIES:
            feet |= set(_subtree(model, model.body(prefix + name).id))
        bodies = model.geom_bodyid
        self._robot_geom = np.isin(bodies, list(robot))
        self._scene_geom = ~self._robot_geom
        self._nonfoot_geom = self._robot_geom & ~np.isin(bodies, list(feet))
        self._foot_geoms = np.flatnonzero(
            np.isin(bodies, list(feet)) & ((model.geom_contype | model.geom_conaffinity) > 0)
        )
        self._joint_qadr = {
            n: int(model.jnt_qposadr[model.joint(prefix + n).id]) for n in G1.JOINT_NAMES
        }
        names = [model.geom(g).name for g in range(model.ngeom)]
        self._obstacle_geom = np.array([n.startswith(OBSTACLE_PREFIX) for n in names], bool)
        fe = self.config.front_end
        self.front_end = CommandFrontEnd(fe) if fe is not None else None
        self.contacts = ContactLog()
        self._normals: np.ndarray | None = None
        self._clearance: np.ndarray | None = None
        self._debt = 0.0
        self.drift = OdometryDrift(self.config.odometry)
        self.estimator = BodyEstimator(self.config.sensing)
        self._recording = False
        self._command = Twist()
        self._command_until = 0.0
        self.collisions = 0
        self.contact_collisions = 0
        self.grid_collisions = 0
        self.fell = False

    # -- Plant ------------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated seconds since :meth:`reset` (after settling)."""
        return float(self.data.time)

    @property
    def pose2d(self) -> np.ndarray:
        """The odometry pose (x, y, yaw) (alias of :meth:`odometry`)."""
        return self.odometry()

    @property
    def contact_times(self) -> list[float]:
        """Simulated times (s) of the onsets of robot contact with obstacle boxes."""
        return list(self.contacts.times)

    def reset(self, pose2d: np.ndarray) -> None:
        """Stand the robot at ``pose2d`` (x, y, yaw), let it settle; time restarts at 0.

        After settling the standing robot is moved (x, y, yaw only) so that its true base pose
        is ``pose2d`` exactly."""
        x, y, yaw = (float(v) for v in pose2d)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = self._free_q
        write_free_joint(d.qpos, q, (x, y, self.floor_z + 1.0), yaw)
        self.controller.reset()
        self.controller.write_default_pose(d)
        mujoco.mj_kinematics(m, d)
        d.qpos[q + 2] += self.floor_z + self.config.drop_height - self._lowest_sole_z()
        mujoco.mj_forward(m, d)
        self._debt = 0.0
        if self.front_end is not None:
            self.front_end.reset()
        self._command, self._command_until = Twist(), 0.0
        self._recording = False
        self._run(self.config.settle_s, Twist())
        if self.front_end is not None:
            self.front_end.reset()
        self._place(np.array([x, y, yaw]))
        d.time = 0.0
        self.collisions = self.contact_collisions = self.grid_collisions = 0
        self.contacts.reset()
        self.fell = self._has_fallen()
        mujoco.mj_forward(m, d)
        self.drift.reset(self.true_pose2d())
        self.estimator.reset()
        self.estimator.record(self.time, self.true_body_state())
        self._recording = True

    def stop(self) -> None:
        """Stop now (the policy is commanded per period: nothing held to drop)."""

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Command ``twist`` for ``dt`` seconds of simulation (whole policy steps, carried over)."""
        self._command, self._command_until = twist, self.time + self.config.command_duration_s
        twist, refused = self._grid_guard(twist, dt)
        if self.front_end is not None:
            self.front_end.send(twist, self.front_end.command.command_duration_s, self.time)
        return self._step(dt, twist, refused)

    def command(self, twist: Twist, duration: float) -> None:
        """Send ``twist`` now, valid for ``duration`` seconds (the SDK's ``SetVelocity``; the
        front end lapses it); needs the front end."""
        if self.front_end is None:
            raise ConfigError("timed commands need the command front end (front_end=None here)")
        self.front_end.send(twist, duration, self.time)

    def advance(self, dt: float) -> PlantStep:
        """Let ``dt`` seconds pass under the commands sent so far (front end only)."""
        if self.front_end is None:
            raise ConfigError("timed commands need the command front end (front_end=None here)")
        return self._step(dt, Twist(), False)

    def _step(self, dt: float, twist: Twist, refused: bool) -> PlantStep:
        return self._finish(dt, self._run(dt, twist), refused)

    def _finish(self, dt: float, touched: bool, refused: bool) -> PlantStep:
        """Odometry, collision counts and the fall check after ``dt`` s were simulated."""
        self.drift.update(self.true_pose2d(), dt)
        collided = touched or refused
        self.contact_collisions += int(touched)
        self.grid_collisions += int(refused)
        self.collisions += int(collided)
        self.fell = self.fell or self._has_fallen()
        return PlantStep(self.odometry(), collided, self.fell)

    def coast(self, dt: float) -> PlantStep:
        """No new command for ``dt`` seconds: the last one runs out its validity, then zero (the
        command front end lapses it where there is one: :meth:`advance`)."""
        if self.front_end is not None:
            return self.advance(dt)
        valid = max(0.0, min(dt, self._command_until - self.time))
        steps = [(valid, self._command), (dt - valid, Twist())]
        touched = refused = False
        for seconds, twist in steps:
            if seconds <= 1e-9:
                continue
            twist, guard = self._grid_guard(twist, seconds)
            touched = self._run(seconds, twist) or touched
            refused = refused or guard
        return self._finish(dt, touched, refused)

    def odometry(self) -> np.ndarray:
        """The drifting estimate of the base pose (x, y, yaw); the truth with drift rates 0."""
        return self.drift.estimate

    def true_pose2d(self) -> np.ndarray:
        """The true base pose (x, y, yaw) under the pelvis."""
        d = self.data
        x, y = d.xpos[self._pelvis, :2]
        r = d.xmat[self._pelvis].reshape(3, 3)
        return np.array([float(x), float(y), math.atan2(r[1, 0], r[0, 0])])

    def body_state(self) -> BodyState:
        """Joint positions, pelvis roll / pitch (relative to its yaw frame), pelvis height, as
        the robot's estimator reports them now (``sensing``: late and noisy)."""
        return self.estimator.view(self.time)

    def capture_body_state(self) -> BodyState:
        """The body state the robot pairs with a camera frame captured now (the estimator's
        view of ``camera_imu_offset_s`` earlier)."""
        return self.estimator.view(self.time - self.config.sensing.camera_imu_offset_s)

    def true_body_state(self) -> BodyState:
        """The true joint positions, pelvis attitude and height now."""
        return body_state_mujoco(self.data, self._free_q, self._joint_qadr, self.floor_z)

    def _place(self, pose2d: np.ndarray) -> None:
        """Move the whole (standing) robot so its true base pose is ``pose2d`` exactly.

        Settling moves the base by a centimetre or two; this shifts the free joint in x, y and
        turns it about the world z axis (linear velocity turned with it), nothing else.
        """
        d, q = self.data, self._free_q
        v = self.controller.free_qvel_address
        x, y, yaw = self.true_pose2d()
        turn = wrap_angle(float(pose2d[2]) - yaw)
        dq = np.array([math.cos(turn / 2), 0.0, 0.0, math.sin(turn / 2)])
        quat = np.empty(4)
        mujoco.mju_mulQuat(quat, dq, d.qpos[q + 3 : q + 7].copy())
        d.qpos[q + 3 : q + 7] = quat
        d.qpos[q : q + 2] = pose2d[:2]
        d.qvel[v : v + 3] = rot_z(turn) @ d.qvel[v : v + 3]
        mujoco.mj_forward(self.model, d)

    # -- measurements -----------------------------------------------------------------------------

    def torso_tilt(self) -> float:
        """Angle (rad) between the torso's z axis and the world's."""
        z = self.data.xmat[self._torso].reshape(3, 3)[2, 2]
        return math.acos(max(-1.0, min(1.0, float(z))))

    def _has_fallen(self) -> bool:
        height = float(self.data.xpos[self._pelvis, 2]) - self.floor_z
        tilt = math.degrees(self.torso_tilt())
        return height < self.config.fall_height or tilt > self.config.fall_tilt_deg

    def _lowest_sole_z(self) -> float:
        m, d = self.model, self.data
        lowest = math.inf
        for g in self._foot_geoms:
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
                signs = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
                corners = d.geom_xpos[g] + (signs * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
                lowest = min(lowest, float(corners[:, 2].min()))
            else:  # spheres, capsules: centre (and segment ends) minus the radius
                r = d.geom_xmat[g].reshape(3, 3)
                half = m.geom_size[g, 1] if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0
                ends = d.geom_xpos[g] + np.outer([-half, half], r[:, 2])
                lowest = min(lowest, float(ends[:, 2].min() - m.geom_size[g, 0]))
        return lowest

    def _touching(self) -> tuple[bool, bool]:
        """(a non-foot robot geom touches scene geometry, any robot geom touches an obstacle)."""
        n = self.data.ncon
        if n == 0:
            return False, False
        pairs = self.data.contact.geom[:n]
        a, b = pairs[:, 0], pairs[:, 1]
        hit = (self._nonfoot_geom[a] & self._scene_geom[b]) | (
            self._nonfoot_geom[b] & self._scene_geom[a]
        )
        robot = self._robot_geom
        box = (robot[a] & self._obstacle_geom[b]) | (robot[b] & self._obstacle_geom[a])
        return bool(hit.any()), bool(box.any())

    # -- simulation -------------------------------------------------------------------------------

    def _run(self, seconds: float, twist: Twist) -> bool:
        """Simulate ``seconds`` (whole policy steps; the remainder carries over) under ``twist``.

        Returns whether a non-foot robot geom touched scene geometry.
        """
        m, d, ctl = self.model, self.data, self.controller
        step = self.config.physics.control_dt
        ctl.set_command(twist.vx, twist.vy, twist.wz)
        self._debt += seconds
        touched = contact = False
        while self._debt >= step - 1e-9:
            self._debt -= step
            if self.front_end is not None:
                ctl.set_command(*self.front_end.target(float(d.time)))
            ctl.policy_step(d)
            for _ in range(self.config.physics.decimation):
                ctl.apply_torques(d)
                mujoco.mj_step(m, d)
                hit, box = self._touching()
                touched, contact = touched or hit, contact or box
            if self._recording:
                self.estimator.record(float(d.time), self.true_body_state())
        self.contacts.update(contact, float(d.time))
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        return touched

    def _grid_guard(self, twist: Twist, dt: float) -> tuple[Twist, bool]:
        """The second line: drop the part of a move that would leave the free grid.

        The commanded displacement over ``max(dt, guard_lookahead_s)`` (the walking body needs
        about half a second to stop) is checked against the walkable grid; when it ends on a
        non-free cell and lowers the signed clearance (distance to the nearest non-free cell
        inside the free grid, minus the distance to the free grid outside it), its component
        along the clearance gradient's opposite is removed. Moves back toward the free grid
        are never held.
        """
        grid = self.walkable
        if grid is None or not self.config.grid_guard:
            return twist, False
        x, y, yaw = self.true_pose2d()
        c, s = math.cos(yaw), math.sin(yaw)
        world_v = np.array([c * twist.vx - s * twist.vy, s * twist.vx + c * twist.vy])
        horizon = max(dt, self.config.guard_lookahead_s)
        start = np.array([x, y])
        end = start + world_v * horizon
        if grid.segment_free(start, end) or self._clearance_at(end) >= self._clearance_at(start):
            return twist, False
        normal = self._normal_at(start)
        into = float(world_v @ normal)
        if into >= 0:
            return twist, False
        slide = world_v - into * normal
        vx = c * slide[0] + s * slide[1]
        vy = -s * slide[0] + c * slide[1]
        return Twist(vx, vy, twist.wz), True

    def _signed_clearance(self) -> np.ndarray:
        if self._clearance is None:
            from scipy import ndimage

            grid = self.walkable
            outside = ndimage.distance_transform_edt(~grid.free) * grid.resolution
            self._clearance = grid.clearance - outside
            gi, gj = np.gradient(self._clearance)  # along rows (y) and columns (x)
            self._normals = np.stack([gj, gi], axis=-1)
        return self._clearance

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        grid = self.walkable
        i, j = np.clip(grid.world_to_cell(xy), 0, np.array(grid.shape) - 1)
        return int(i), int(j)

    def _clearance_at(self, xy: np.ndarray) -> float:
        """Signed clearance (m) of the cell under world ``xy`` (clamped to the grid)."""
        return float(self._signed_clearance()[self._cell(xy)])

    def _normal_at(self, xy: np.ndarray) -> np.ndarray:
        """Unit vector (world xy) of increasing signed clearance, away from obstacles."""
        self._signed_clearance()
        n = self._normals[self._cell(xy)]
        norm = float(np.linalg.norm(n))
        return n / norm if norm > 1e-9 else np.zeros(2)


__all__ = ["PhysicsPlant", "PhysicsPlantConfig"]
