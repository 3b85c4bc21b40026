"""The G1's pretrained velocity policy (holosoma FastSAC / PPO, ONNX) driving a MuJoCo model.

The policy files ship in the PyPI wheel ``holosoma-inference==0.1.3`` (Apache-2.0) as
``holosoma_inference/models/loco/g1_29dof/{fastsac,ppo}_g1_29dof.onnx``; they are read through
:mod:`importlib.resources` and run with ``onnxruntime`` on CPU (the wheel's own dependencies are not
needed: install it with ``pip install --no-deps``). The ONNX metadata gives the joint order
(``dof_names``), the PD gains (``kp``, ``kd``) and the command ranges; the default pose and the
action scale come from holosoma_inference's G1 config (:data:`DEFAULT_JOINT_POSITIONS`,
:attr:`LocomotionConfig.action_scale`).

Per policy step (50 Hz): the gait phase advances (:class:`GaitPhase`), the observation
(:func:`build_observation`, 100 values) is read from the simulation, the policy answers 29 actions
(clipped to +-100), the joint targets become ``default + action_scale * action``. The PD torque
``kp (target - q) - kd qdot`` is recomputed at EVERY physics step (200 Hz) and clipped to the
actuators' effort limits (:meth:`LocomotionController.apply_torques`).

Frames: the base angular velocity and the projected gravity are in the pelvis (body) frame; the
velocity command is in the base frame (x forward, y left), m/s and rad/s.
"""

from __future__ import annotations

import importlib.resources
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from importlib.resources.abc import Traversable
from types import MappingProxyType
from typing import Final, NamedTuple

import mujoco
import numpy as np

from traj_vln_mj.errors import ConfigError, RobotModelError, TrajVlnError
from traj_vln_mj.robot.constants import G1

#: What installs the policy files (the wheel's declared dependencies are not needed).
POLICY_INSTALL: Final = "pip install --no-deps holosoma-inference==0.1.3"
_POLICY_PACKAGE = "holosoma_inference"
_POLICY_FOLDER = ("models", "loco", "g1_29dof")
_ONNXRUNTIME_MISSING = 'the physics plant needs onnxruntime: pip install -e ".[physics]"'


class LocomotionPolicyError(TrajVlnError, RuntimeError):
    """The locomotion policy cannot be loaded or does not fit the robot."""


class PolicyName(StrEnum):
    """The G1 29-DoF velocity policies shipped by holosoma-inference."""

    FASTSAC = "fastsac"
    PPO = "ppo"


#: holosoma_inference's G1 29-DoF default joint pose (radians), the zero of the policy's actions.
DEFAULT_JOINT_POSITIONS: Final = MappingProxyType(
    dict(
        zip(
            G1.JOINT_NAMES,
            (
                *(-0.312, 0.0, 0.0, 0.669, -0.363, 0.0),  # left leg
                *(-0.312, 0.0, 0.0, 0.669, -0.363, 0.0),  # right leg
                *(0.0, 0.0, 0.0),  # waist
                *(0.2, 0.2, 0.0, 0.6, 0.0, 0.0, 0.0),  # left arm
                *(0.2, -0.2, 0.0, 0.6, 0.0, 0.0, 0.0),  # right arm
            ),
            strict=True,
        )
    )
)

#: Observation terms (name, size) of the policy, as holosoma lists them; the policy input is their
#: concatenation in ALPHABETICAL order of the names (:func:`build_observation`).
OBSERVATION_TERMS: Final = (
    ("base_ang_vel", 3),
    ("projected_gravity", 3),
    ("command_lin_vel", 2),
    ("command_ang_vel", 1),
    ("dof_pos", 29),
    ("dof_vel", 29),
    ("actions", 29),
    ("sin_phase", 2),
    ("cos_phase", 2),
)
#: Scales applied to the raw terms (holosoma's ``loco_g1_29dof`` observation config).
OBSERVATION_SCALES: Final = MappingProxyType({"base_ang_vel": 0.25, "dof_vel": 0.05})
#: Clip of the raw policy output (and of the last action fed back).
ACTION_CLIP: Final = 100.0


@dataclass(frozen=True, kw_only=True)
class LocomotionConfig:
    """Settings of the policy (holosoma's G1 locomotion task by default).

    ``action_scale``: radians per unit action; ``gait_period``: seconds per gait cycle;
    ``policy_dt``: seconds per policy step; ``standing_threshold``: below this command norm (m/s
    and rad/s) the robot stands (both phases pi).
    """

    policy: PolicyName = PolicyName.FASTSAC
    action_scale: float = 0.25
    gait_period: float = 1.0
    policy_dt: float = 0.02
    standing_threshold: float = 0.01

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "policy", PolicyName(self.policy))
        except ValueError:
            raise ConfigError(
                f"unknown locomotion policy {self.policy!r}; known: "
                + ", ".join(p.value for p in PolicyName)
            ) from None
        for name in ("action_scale", "gait_period", "policy_dt"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"locomotion {name} must be > 0, got {getattr(self, name)}")


class PolicyMetadata(NamedTuple):
    """What the ONNX file says about itself: joint order, PD gains (N m/rad, N m s/rad), ranges."""

    dof_names: tuple[str, ...]
    kp: np.ndarray
    kd: np.ndarray
    command_ranges: Mapping[str, tuple[float, float]]


def policy_resource(name: PolicyName | str = PolicyName.FASTSAC) -> Traversable:
    """The packaged ONNX file of policy ``name`` (an :mod:`importlib.resources` traversable).

    Raises :class:`LocomotionPolicyError` with the install command when the package is missing.
    """
    name = PolicyName(name)
    try:
        folder = importlib.resources.files(_POLICY_PACKAGE).joinpath(*_POLICY_FOLDER)
    except ModuleNotFoundError:
        raise LocomotionPolicyError(
            f"the physics plant needs the G1 policy package: {POLICY_INSTALL}"
        ) from None
    resource = folder.joinpath(f"{name.value}_g1_29dof.onnx")
    if not resource.is_file():
        raise LocomotionPolicyError(
            f"{_POLICY_PACKAGE} has no {'/'.join(_POLICY_FOLDER)}/{name.value}_g1_29dof.onnx; "
            f"install the version this project uses: {POLICY_INSTALL}"
        )
    return resource


def require_policy(name: PolicyName | str = PolicyName.FASTSAC) -> None:
    """Raise :class:`LocomotionPolicyError` (one line, with the install command) unless
    onnxruntime and the policy file of ``name`` are installed; loads nothing."""
    import importlib.util

    if importlib.util.find_spec("onnxruntime") is None:
        raise LocomotionPolicyError(_ONNXRUNTIME_MISSING)
    policy_resource(name)


def parse_metadata(meta: Mapping[str, str], source: str = "policy") -> PolicyMetadata:
    """Parse the ONNX custom metadata (JSON strings) into :class:`PolicyMetadata`."""
    try:
        names = tuple(json.loads(meta["dof_names"]))
        kp = np.asarray(json.loads(meta["kp"]), dtype=np.float64)
        kd = np.asarray(json.loads(meta["kd"]), dtype=np.float64)
        ranges_raw = json.loads(meta.get("command_ranges", "{}"))
    except (KeyError, ValueError, TypeError) as err:
        raise LocomotionPolicyError(
            f"{source}: ONNX metadata needs JSON dof_names, kp, kd ({err})"
        ) from None
    if not (len(names) == len(kp) == len(kd)):
        raise LocomotionPolicyError(
            f"{source}: dof_names, kp, kd have {len(names)}, {len(kp)}, {len(kd)} entries"
        )
    ranges = {k: (float(v[0]), float(v[1])) for k, v in ranges_raw.items()}
    return PolicyMetadata(names, kp, kd, MappingProxyType(ranges))


class OnnxPolicy:
    """One ONNX velocity policy on CPU: ``(100,)`` observation -> ``(29,)`` action."""

    def __init__(self, name: PolicyName | str = PolicyName.FASTSAC) -> None:
        try:
            import onnxruntime as ort
        except ModuleNotFoundError:
            raise LocomotionPolicyError(_ONNXRUNTIME_MISSING) from None
        self.name = PolicyName(name)
        resource = policy_resource(self.name)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self._session = ort.InferenceSession(
            resource.read_bytes(), sess_options=options, providers=["CPUExecutionProvider"]
        )
        self._input = self._session.get_inputs()[0].name
        self.metadata = parse_metadata(
            self._session.get_modelmeta().custom_metadata_map, f"{self.name.value} policy"
        )
        self.observation_size = int(self._session.get_inputs()[0].shape[-1])

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        """The raw action (29,) for one observation (100,)."""
        obs = np.asarray(observation, dtype=np.float32).reshape(1, -1)
        return self._session.run(None, {self._input: obs})[0][0].astype(np.float64)


def build_observation(terms: Mapping[str, np.ndarray]) -> np.ndarray:
    """Concatenate the (already scaled) terms of :data:`OBSERVATION_TERMS` in alphabetical order.

    Raises :class:`ConfigError` for a missing term or one of the wrong size.
    """
    sizes = dict(OBSERVATION_TERMS)
    parts = []
    for name in sorted(sizes):
        if name not in terms:
            raise ConfigError(f"observation term {name!r} is missing; needed: {sorted(sizes)}")
        value = np.asarray(terms[name], dtype=np.float64).reshape(-1)
        if value.size != sizes[name]:
            raise ConfigError(
                f"observation term {name!r} has {value.size} values, not {sizes[name]}"
            )
        parts.append(value)
    return np.concatenate(parts)


class GaitPhase:
    """The two-foot gait phase [left, right] (radians in [-pi, pi)) of holosoma's G1 policy.

    :meth:`step` (once per policy step, before the observation): advance by
    ``2 pi * policy_dt / gait_period`` and wrap; while the command is (near) zero both phases are
    pi (standing); on the first moving step after standing the phase restarts at [0, pi].
    """

    def __init__(self, config: LocomotionConfig | None = None) -> None:
        self.config = config or LocomotionConfig()
        self.dphase = 2.0 * math.pi * self.config.policy_dt / self.config.gait_period
        self.reset()

    def reset(self) -> None:
        """Back to [0, pi], not standing (holosoma's initial state)."""
        self.phase = np.array([0.0, math.pi])
        self.standing = False

    def step(self, lin_vel: tuple[float, float], ang_vel: float) -> np.ndarray:
        """Advance one policy step under the command ``lin_vel`` (m/s), ``ang_vel`` (rad/s)."""
        two_pi = 2.0 * math.pi
        left, right = (math.fmod(p + self.dphase + math.pi, two_pi) - math.pi for p in self.phase)
        still = self.config.standing_threshold
        if math.hypot(*lin_vel) < still and abs(ang_vel) < still:
            left = right = math.pi
            self.standing = True
        elif self.standing:
            left, right = 0.0, math.pi
            self.standing = False
        self.phase = np.array([left, right])
        return self.phase.copy()


def _index(addresses: list[int]) -> slice | np.ndarray:
    """A slice when the addresses are consecutive (the usual case: cheaper indexing), else an
    index array."""
    if addresses == list(range(addresses[0], addresses[0] + len(addresses))):
        return slice(addresses[0], addresses[0] + len(addresses))
    return np.array(addresses)


def _joint_indices(model: mujoco.MjModel, names: tuple[str, ...], prefix: str) -> list[int]:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + n) for n in names]
    missing = [n for n, i in zip(names, ids, strict=True) if i < 0]
    if missing:
        raise LocomotionPolicyError(
            f"the policy's joints are not all in the robot model; missing: {', '.join(missing)}"
        )
    return ids


class LocomotionController:
    """The velocity policy bound to a MuJoCo model of the G1 (with :mod:`physics_model` motors).

    ``policy``: an :class:`OnnxPolicy` (or any callable with ``metadata`` and ``(100,) -> (29,)``).
    The model needs every policy joint (:class:`LocomotionPolicyError` lists the missing ones) and
    a ``<motor>`` actuator on each (named as the joint). ``prefix``: the robot's attach prefix.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        policy: OnnxPolicy,
        *,
        config: LocomotionConfig | None = None,
        prefix: str = "",
    ) -> None:
        self.config = config or LocomotionConfig()
        self.policy = policy
        meta: PolicyMetadata = policy.metadata
        names = meta.dof_names
        unknown = [n for n in names if n not in DEFAULT_JOINT_POSITIONS]
        if unknown:
            raise LocomotionPolicyError(
                f"the policy drives joints with no default pose: {', '.join(unknown)}"
            )
        jids = _joint_indices(model, names, prefix)
        self.joint_names = names
        self._qadr = _index([int(model.jnt_qposadr[j]) for j in jids])
        self._dadr = _index([int(model.jnt_dofadr[j]) for j in jids])
        acts = []
        for n, j in zip(names, jids, strict=True):
            found = [
                a
                for a in range(model.nu)
                if model.actuator_trnid[a, 0] == j
                and model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
            ]
            if not found:
                raise RobotModelError(
                    f"joint {n!r} has no actuator; build the model with "
                    "traj_vln_mj.robot.physics_model.make_physics_ready"
                )
            acts.append(found[0])
        self._act = _index(acts)
        self._tau_lo = model.actuator_ctrlrange[self._act, 0].copy()
        self._tau_hi = model.actuator_ctrlrange[self._act, 1].copy()
        pelvis = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + G1.ROOT_BODY)
        free = [
            j
            for j in range(model.njnt)
            if model.jnt_bodyid[j] == pelvis and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        ]
        if pelvis < 0 or not free:
            raise RobotModelError(f"body {prefix + G1.ROOT_BODY!r} with a free joint is needed")
        self._free_q = int(model.jnt_qposadr[free[0]])
        self._free_v = int(model.jnt_dofadr[free[0]])
        self.default = np.array([DEFAULT_JOINT_POSITIONS[n] for n in names])
        self.kp, self.kd = meta.kp.copy(), meta.kd.copy()
        ranges = meta.command_ranges
        self._vx_range = ranges.get("lin_vel_x", (-1.0, 1.0))
        self._vy_range = ranges.get("lin_vel_y", (-1.0, 1.0))
        self._wz_range = ranges.get("ang_vel_yaw", (-1.0, 1.0))
        self.phase = GaitPhase(self.config)
        self.reset()

    @property
    def free_qpos_address(self) -> int:
        """Index in ``qpos`` of the pelvis free joint (position xyz, then quaternion wxyz)."""
        return self._free_q

    @property
    def free_qvel_address(self) -> int:
        """Index in ``qvel`` of the pelvis free joint (linear world velocity, then angular body
        velocity)."""
        return self._free_v

    def reset(self) -> None:
        """Zero command, zero last action, targets at the default pose, phase restarted."""
        self.command = np.zeros(3)
        self.last_action = np.zeros(len(self.joint_names))
        self.target = self.default.copy()
        self.phase.reset()

    def set_command(self, vx: float, vy: float, wz: float) -> np.ndarray:
        """Set the base velocity command (m/s, m/s, rad/s), clipped to the policy's ranges."""
        self.command = np.array(
            [
                float(np.clip(vx, *self._vx_range)),
                float(np.clip(vy, *self._vy_range)),
                float(np.clip(wz, *self._wz_range)),
            ]
        )
        return self.command.copy()

    def observation(self, data: mujoco.MjData, phase: np.ndarray) -> np.ndarray:
        """The policy input (100,) for the state in ``data`` and gait ``phase``."""
        quat = data.qpos[self._free_q + 3 : self._free_q + 7]
        world_R_pelvis = np.empty(9)
        mujoco.mju_quat2Mat(world_R_pelvis, quat)
        gravity = world_R_pelvis.reshape(3, 3).T @ np.array([0.0, 0.0, -1.0])
        # a free joint's angular velocity (qvel[3:6]) is in the body frame
        ang_vel = data.qvel[self._free_v + 3 : self._free_v + 6]
        return build_observation(
            {
                "actions": self.last_action,
                "base_ang_vel": ang_vel * OBSERVATION_SCALES["base_ang_vel"],
                "command_ang_vel": self.command[2:3],
                "command_lin_vel": self.command[:2],
                "cos_phase": np.cos(phase),
                "dof_pos": data.qpos[self._qadr] - self.default,
                "dof_vel": data.qvel[self._dadr] * OBSERVATION_SCALES["dof_vel"],
                "projected_gravity": gravity,
                "sin_phase": np.sin(phase),
            }
        )

    def policy_step(self, data: mujoco.MjData) -> np.ndarray:
        """One policy step: advance the phase, run the policy, set the joint targets (rad)."""
        phase = self.phase.step((self.command[0], self.command[1]), self.command[2])
        action = np.clip(self.policy(self.observation(data, phase)), -ACTION_CLIP, ACTION_CLIP)
        self.last_action = action
        self.target = self.default + self.config.action_scale * action
        return self.target.copy()

    def torques(self, data: mujoco.MjData) -> np.ndarray:
        """PD torques (N m) toward the current targets, clipped to the effort limits."""
        q = data.qpos[self._qadr]
        qd = data.qvel[self._dadr]
        tau = self.kp * (self.target - q) - self.kd * qd
        return np.minimum(np.maximum(tau, self._tau_lo), self._tau_hi)

    def apply_torques(self, data: mujoco.MjData) -> None:
        """Write :meth:`torques` into ``data.ctrl`` (call before every physics step)."""
        data.ctrl[self._act] = self.torques(data)

    def write_default_pose(self, data: mujoco.MjData) -> None:
        """Set the policy joints of ``data.qpos`` to the default pose, their velocities to 0."""
        data.qpos[self._qadr] = self.default
        data.qvel[self._dadr] = 0.0


__all__ = [
    "ACTION_CLIP",
    "DEFAULT_JOINT_POSITIONS",
    "OBSERVATION_SCALES",
    "OBSERVATION_TERMS",
    "POLICY_INSTALL",
    "GaitPhase",
    "LocomotionConfig",
    "LocomotionController",
    "LocomotionPolicyError",
    "OnnxPolicy",
    "PolicyMetadata",
    "PolicyName",
    "build_observation",
    "parse_metadata",
    "policy_resource",
    "require_policy",
]
