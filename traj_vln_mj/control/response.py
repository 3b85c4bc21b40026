"""The response plant: the kinematic base with the G1 locomotion controller's measured response.

:class:`ResponsePlant` implements :class:`~traj_vln_mj.control.base.SimulatedPlant` by wrapping the
:class:`~traj_vln_mj.control.plant.KinematicPlant` (fast, deterministic, obstacle-refusing) with
what the robot's own locomotion controller does to a velocity command (:class:`ResponseModel`, the
one implementation, also used by :mod:`traj_vln_mj.control.identify`):

- **Command semantics** (the SDK's ``SetVelocity(vx, vy, wz, duration)``): every command replaces
  the previous one and is valid for its duration, then lapses to zero. ``apply(twist, dt)`` sends
  ``twist`` with ``command_duration_s`` (default just above the control period, as the SDK base
  re-sends); :meth:`ResponsePlant.command` sends any duration (the twin's ``Move``).
- **Latency**: the controller acts on the command signal ``latency_s`` late.
- **Dead band**: a linear speed below ``dead_band_linear`` (yaw rate below ``dead_band_yaw``)
  is zero.
- **Gait start**: a standing robot starts stepping only after a non-zero command has been in
  effect for ``start_hold_s`` without a break (a short pulse starts no step); it stands again
  once the command is zero and it has stopped.
- **Tracking**: per axis first-order toward ``gain * command`` (time constant ``tau_rise_s`` when
  speeding up, ``tau_stop_s`` when slowing down), acceleration limited to ``accel_linear`` /
  ``accel_yaw``.
- **Sway** while stepping: pelvis roll ``A_r sin(2 pi f_r t)`` and pitch
  ``A_p sin(2 pi f_p t + phase)`` (``t``: stepping time), faded in and out with
  ``envelope_tau_s``; written into the posed body (the cameras on the torso really move) and
  reported by :meth:`ResponsePlant.body_state`, as the IMU reports it.
- **Odometry**: :class:`~traj_vln_mj.control.odometry.OdometryDrift` on the true pose.

The parameters are a :class:`ResponseProfile`, loaded from TOML (:func:`load_response_profile`;
the shipped ``assets/g1/response.toml`` says where each value comes from).

Frames: twists and velocities in the base frame (x forward, y left), m/s and rad/s; poses
``(x, y, yaw)`` in the world, metres and radians; roll / pitch in radians about the base axes.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from traj_vln_mj.control.base import BodyState, PlantKind, PlantStep
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.odometry import (
    OdometryDrift,
    OdometryDriftConfig,
    compose_pose2d,
    relative_pose2d,
)
from traj_vln_mj.control.sensing import BodyEstimator, SensorTiming
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.toml_config import config_from_table, load_toml_config

#: The shipped profile (fitted / field-report values with their sources).
DEFAULT_PROFILE_PATH = shipped_dir("assets") / "g1" / "response.toml"


def _check(section: str, obj, *, positive=(), non_negative=()) -> None:
    for name in positive:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{section}.{name} must be a finite number > 0, got {v}")
    for name in non_negative:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{section}.{name} must be a finite number >= 0, got {v}")


@dataclass(frozen=True, kw_only=True)
class CommandResponse:
    """How commands reach the gait: latency (s), dead bands (m/s, rad/s), gait start (s)."""

    latency_s: float = 0.15
    dead_band_linear: float = 0.19
    dead_band_yaw: float = 0.15
    start_hold_s: float = 0.35
    #: Validity of one ``apply`` command (s); the SDK base re-sends every period with 0.25 s.
    command_duration_s: float = 0.25
    #: Speed limits of the controller (m/s, m/s, rad/s): larger commands are clipped to them.
    max_vx: float = 0.8
    max_vy: float = 0.5
    max_wz: float = 1.0

    def __post_init__(self) -> None:
        _check(
            "command",
            self,
            positive=("command_duration_s", "max_vx", "max_vy", "max_wz"),
            non_negative=("latency_s", "dead_band_linear", "dead_band_yaw", "start_hold_s"),
        )


@dataclass(frozen=True, kw_only=True)
class Tracking:
    """First-order velocity tracking: settled gains, time constants (s), acceleration limits."""

    gain_vx: float = 0.82
    gain_vy: float = 0.82
    gain_wz: float = 0.94
    tau_rise_s: float = 0.28
    tau_stop_s: float = 0.24
    accel_linear: float = 2.0
    accel_yaw: float = 4.0

    def __post_init__(self) -> None:
        _check(
            "tracking",
            self,
            positive=("tau_rise_s", "tau_stop_s", "accel_linear", "accel_yaw"),
            non_negative=("gain_vx", "gain_vy", "gain_wz"),
        )

    def gains(self) -> np.ndarray:
        """(gain_vx, gain_vy, gain_wz)."""
        return np.array([self.gain_vx, self.gain_vy, self.gain_wz])


@dataclass(frozen=True, kw_only=True)
class Sway:
    """Pelvis sway while stepping: amplitudes (deg, half peak to peak), frequencies (Hz)."""

    roll_amplitude_deg: float = 3.25
    roll_frequency_hz: float = 1.0
    pitch_amplitude_deg: float = 0.9
    pitch_frequency_hz: float = 2.0
    pitch_phase_deg: float = 0.0
    envelope_tau_s: float = 0.3

    def __post_init__(self) -> None:
        _check(
            "sway",
            self,
            positive=("envelope_tau_s",),
            non_negative=(
                "roll_amplitude_deg",
                "roll_frequency_hz",
                "pitch_amplitude_deg",
                "pitch_frequency_hz",
            ),
        )


@dataclass(frozen=True, kw_only=True)
class ResponseProfile:
    """Everything the response plant does to a command (TOML sections of the same names)."""

    command: CommandResponse = field(default_factory=CommandResponse)
    tracking: Tracking = field(default_factory=Tracking)
    sway: Sway = field(default_factory=Sway)
    odometry: OdometryDriftConfig = field(default_factory=OdometryDriftConfig)
    #: IMU / joint-state latency and noise, camera-IMU offset (what ``body_state()`` reports).
    sensing: SensorTiming = field(default_factory=SensorTiming)
    #: Integration step of the response (s); ``apply`` periods are split into whole substeps.
    substep_s: float = 0.01

    def __post_init__(self) -> None:
        _check("profile", self, positive=("substep_s",))


#: TOML section name -> the dataclass of that section.
_SECTIONS: dict[str, type] = {
    "command": CommandResponse,
    "tracking": Tracking,
    "sway": Sway,
    "odometry": OdometryDriftConfig,
    "sensing": SensorTiming,
}


def profile_from_dict(raw: dict, *, source: str = "response profile") -> ResponseProfile:
    """A :class:`ResponseProfile` from a TOML-shaped dict; one-line :class:`ConfigError` naming
    the field (unknown sections and keys, wrong types, out-of-range values)."""
    return config_from_table(ResponseProfile, raw, source=source)


def load_response_profile(path: str | Path | None = None) -> ResponseProfile:
    """Read a response profile TOML (default: the shipped ``assets/g1/response.toml``)."""
    path = Path(path) if path is not None else DEFAULT_PROFILE_PATH
    return load_toml_config(path, ResponseProfile, what="response profile")


def shipped_odometry_drift() -> OdometryDriftConfig:
    """The G1's odometry drift of the shipped profile (``[odometry]`` of ``response.toml``), which
    every simulated plant with odometry drift uses by default."""
    return load_response_profile().odometry


def profile_to_toml(profile: ResponseProfile, comments: dict[str, str] | None = None) -> str:
    """TOML text of ``profile``; ``comments`` maps ``section.key`` to a trailing comment."""
    comments = comments or {}
    lines = [f"substep_s = {profile.substep_s!r}"]
    for name in _SECTIONS:
        lines += ["", f"[{name}]"]
        section = getattr(profile, name)
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            text = f"{f.name} = {value!r}"
            note = comments.get(f"{name}.{f.name}")
            lines.append(f"{text}  # {note}" if note else text)
    return "\n".join(lines) + "\n"


# -- the controller's response (pure dynamics, no MuJoCo) ---------------------------------------


class SwayAngles(NamedTuple):
    """Pelvis roll and pitch (radians, about the base axes)."""

    roll: float
    pitch: float


class ResponseModel:
    """The locomotion controller's velocity response to timed commands (see the module doc).

    Time starts at 0 on :meth:`reset`; :meth:`command` sends at the current time; :meth:`advance`
    integrates and returns the base-frame velocity of each substep.
    """

    def __init__(self, profile: ResponseProfile | None = None) -> None:
        self.profile = profile or ResponseProfile()
        self.reset()

    def reset(self) -> None:
        """Standing still, no command, time 0."""
        self.time = 0.0
        self._v = [0.0, 0.0, 0.0]
        self.walking = False
        self._hold = 0.0
        self._gait_t = 0.0
        self._envelope = 0.0
        # (arrival time, (vx, vy, wz), duration)
        self._queue: deque[tuple[float, tuple[float, float, float], float]] = deque()
        self._active: tuple[float, tuple[float, float, float], float] | None = None

    @property
    def velocity(self) -> np.ndarray:
        """Base-frame velocity (vx, vy, wz) now (m/s, rad/s)."""
        return np.array(self._v)

    def clone(self) -> ResponseModel:
        """An independent copy of the state (the profile is shared: it is frozen)."""
        other = ResponseModel.__new__(ResponseModel)
        other.__dict__.update(self.__dict__)
        other._v = list(self._v)
        other._queue = deque(self._queue)
        return other

    def command(self, twist: Twist | tuple[float, float, float], duration: float) -> None:
        """Send a command now, valid for ``duration`` seconds (replaces the previous one)."""
        v = twist.as_tuple() if isinstance(twist, Twist) else tuple(twist)
        self._queue.append((self.time, tuple(float(c) for c in v), float(duration)))

    def stop(self) -> None:
        """Drop every command now (queued or in force): zero twist at once, no latency."""
        self._queue.clear()
        self._active = None

    def target(self, t: float) -> tuple[float, float, float]:
        """The command in effect at the controller at time ``t`` (latency, lapse, dead band,
        speed limits)."""
        cfg = self.profile.command
        seen = t - cfg.latency_s
        while self._queue and self._queue[0][0] <= seen + 1e-12:
            self._active = self._queue.popleft()
        if self._active is None:
            return (0.0, 0.0, 0.0)
        arrived, (vx, vy, wz), duration = self._active
        if seen >= arrived + duration - 1e-12:
            return (0.0, 0.0, 0.0)
        if math.hypot(vx, vy) < cfg.dead_band_linear:
            vx = vy = 0.0
        if abs(wz) < cfg.dead_band_yaw:
            wz = 0.0
        return (
            max(-cfg.max_vx, min(cfg.max_vx, vx)),
            max(-cfg.max_vy, min(cfg.max_vy, vy)),
            max(-cfg.max_wz, min(cfg.max_wz, wz)),
        )

    def advance(self, seconds: float) -> np.ndarray:
        """Integrate ``seconds`` in whole substeps; (n, 4) rows of (h, vx, vy, wz), the mean
        base-frame velocity over each substep of ``h`` seconds."""
        n = max(1, round(seconds / self.profile.substep_s))
        h = seconds / n
        out = np.empty((n, 4))
        for k in range(n):
            before = self._v
            self._substep(h)
            after = self._v
            out[k] = (
                h,
                0.5 * (before[0] + after[0]),
                0.5 * (before[1] + after[1]),
                0.5 * (before[2] + after[2]),
            )
        return out

    def _substep(self, h: float) -> None:
        p = self.profile
        cmd, trk = p.command, p.tracking
        target = self.target(self.time + h)
        moving = target != (0.0, 0.0, 0.0)
        if not self.walking:
            self._hold = self._hold + h if moving else 0.0
            if moving and self._hold >= cmd.start_hold_s - 1e-9:
                self.walking = True
        rise = 1.0 - math.exp(-h / trk.tau_rise_s)
        stop = 1.0 - math.exp(-h / trk.tau_stop_s)
        gains = (trk.gain_vx, trk.gain_vy, trk.gain_wz)
        limits = (trk.accel_linear * h, trk.accel_linear * h, trk.accel_yaw * h)
        v = []
        for i in range(3):
            desired = gains[i] * target[i] if self.walking else 0.0
            vi = self._v[i]
            speeding_up = abs(desired) > abs(vi) and desired * vi >= 0
            dv = (desired - vi) * (rise if speeding_up else stop)
            v.append(vi + max(-limits[i], min(limits[i], dv)))
        self._v = v
        if self.walking and not moving and max(abs(c) for c in v) < 2e-3:
            self.walking = False
            self._v = [0.0, 0.0, 0.0]
            self._hold = 0.0
        sway = p.sway
        goal = 1.0 if self.walking else 0.0
        self._envelope += (goal - self._envelope) * (1.0 - math.exp(-h / sway.envelope_tau_s))
        if self.walking:
            self._gait_t += h
        self.time += h

    def sway(self) -> SwayAngles:
        """Pelvis roll and pitch now (radians)."""
        s, t, e = self.profile.sway, self._gait_t, self._envelope
        roll = (
            e * math.radians(s.roll_amplitude_deg) * math.sin(2 * math.pi * s.roll_frequency_hz * t)
        )
        pitch = (
            e
            * math.radians(s.pitch_amplitude_deg)
            * math.sin(2 * math.pi * s.pitch_frequency_hz * t + math.radians(s.pitch_phase_deg))
        )
        return SwayAngles(roll, pitch)


def integrate_pose2d(start: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """Pose (x, y, yaw; yaw not wrapped) after rows of (h, vx, vy, wz) from ``start`` (midpoint
    heading per row)."""
    x, y, yaw = (float(v) for v in start)
    for h, vx, vy, wz in velocities:
        mid = yaw + 0.5 * wz * h
        c, s = math.cos(mid), math.sin(mid)
        x += (c * vx - s * vy) * h
        y += (s * vx + c * vy) * h
        yaw += wz * h
    return np.array([x, y, yaw])


# -- the plant -----------------------------------------------------------------------------------


class FreeFloorBase:
    """A base on an unbounded free floor that realises every twist exactly and reports the
    pelvis attitude it is posed with: the kinematic plant's interface without a scene or a
    body, for identification experiments and tests (``ResponsePlant(FreeFloorBase())``)."""

    collisions = 0
    floor_z = 0.0

    def __init__(self) -> None:
        self.pelvis_roll_pitch: tuple[float, float] = (0.0, 0.0)
        self._pose = np.zeros(3)
        self.time = 0.0

    def reset(self, pose2d: np.ndarray) -> None:
        """Stand at ``pose2d`` (x, y, yaw); time 0."""
        self._pose = np.asarray(pose2d, dtype=np.float64).copy()
        self.time = 0.0

    def true_pose2d(self) -> np.ndarray:
        """The pose (x, y, yaw)."""
        return self._pose.copy()

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Move by ``twist`` (base frame) for ``dt`` seconds, exactly."""

        self._pose = compose_pose2d(self._pose, np.array(twist.as_tuple()) * dt)
        self.time += dt
        return PlantStep(self._pose.copy(), False)

    def body_state(self) -> BodyState:
        """The posed pelvis attitude, the stand pose's joints."""
        roll, pitch = self.pelvis_roll_pitch
        return BodyState(pelvis_roll=roll, pelvis_pitch=pitch)


class ResponsePlant:
    """The kinematic plant behind the locomotion controller's response (a SimulatedPlant).

    ``base``: a :class:`~traj_vln_mj.control.plant.KinematicPlant` (it poses the body, refuses
    motion into obstacles and counts collisions); ``profile``: the response (default: the shipped
    profile).
    """

    kind = PlantKind.RESPONSE

    def __init__(self, base, profile: ResponseProfile | None = None) -> None:
        self.base = base
        self.profile = profile or load_response_profile()
        self.response = ResponseModel(self.profile)
        self.drift = OdometryDrift(self.profile.odometry)
        self.estimator = BodyEstimator(self.profile.sensing)

    # -- what the world and the twin read from the base
    @property
    def model(self):
        return self.base.model

    @property
    def data(self):
        return self.base.data

    @property
    def walkable(self):
        return self.base.walkable

    @property
    def floor_z(self) -> float:
        return self.base.floor_z

    @property
    def collisions(self) -> int:
        """Control periods of this episode in which the body was refused motion."""
        return self.base.collisions

    @property
    def time(self) -> float:
        """Simulated seconds since :meth:`reset`."""
        return self.base.time

    @property
    def contact_times(self) -> list[float]:
        """Simulated times (s) of the contacts' onsets (the base's; guard off only)."""
        return list(getattr(self.base, "contact_times", ()))

    @property
    def pose2d(self) -> np.ndarray:
        """The odometry pose (alias of :meth:`odometry`)."""
        return self.odometry()

    @property
    def velocity(self) -> np.ndarray:
        """The body's base-frame velocity (vx, vy, wz) now."""
        return self.response.velocity.copy()

    def reset(self, pose2d: np.ndarray) -> None:
        """Stand at ``pose2d`` (x, y, yaw), no command, upright; time restarts at 0."""
        self.response.reset()
        self.base.pelvis_roll_pitch = (0.0, 0.0)
        self.base.reset(pose2d)
        self.drift.reset(self.base.true_pose2d())
        self.estimator.reset()
        self.estimator.record(self.time, self.base.body_state())

    def command(self, twist: Twist, duration: float) -> None:
        """Send ``twist`` now, valid for ``duration`` seconds (the SDK's ``SetVelocity``)."""
        self.response.command(twist, duration)

    def stop(self) -> None:
        """Stop now: the controller drops its command (zero twist at once, no lapse)."""
        self.response.stop()

    def advance(self, dt: float) -> PlantStep:
        """Let ``dt`` seconds pass under the commands sent so far; pose the body once."""
        start = self.base.true_pose2d()
        rows = self.response.advance(dt)
        end = integrate_pose2d(start, rows)
        rel = relative_pose2d(start, end)
        dyaw = float(end[2] - start[2])
        self.base.pelvis_roll_pitch = tuple(self.response.sway())
        step = self.base.apply(Twist(rel[0] / dt, rel[1] / dt, dyaw / dt), dt)
        self.drift.update(self.base.true_pose2d(), dt)
        self.estimator.record(self.time, self.base.body_state())
        return PlantStep(self.odometry(), step.collided, False)

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        """Send ``twist`` (valid ``command_duration_s``) and let one control period pass."""
        self.command(twist, self.profile.command.command_duration_s)
        return self.advance(dt)

    def coast(self, dt: float) -> PlantStep:
        """No new command for ``dt`` seconds: the last one runs out its duration, then lapses."""
        return self.advance(dt)

    def odometry(self) -> np.ndarray:
        """The drifting estimate (x, y, yaw); the truth when the drift rates are 0."""
        return self.drift.estimate

    def true_pose2d(self) -> np.ndarray:
        """The true base pose (x, y, yaw)."""
        return self.base.true_pose2d()

    def body_state(self) -> BodyState:
        """Joint positions and the pelvis attitude of the posed (swaying) body as the robot's
        estimator reports them now (``[sensing]``: late and noisy)."""
        return self.estimator.view(self.time)

    def capture_body_state(self) -> BodyState:
        """The body state the robot pairs with a camera frame captured now (the estimator's
        view of ``camera_imu_offset_s`` earlier)."""
        return self.estimator.view(self.time - self.profile.sensing.camera_imu_offset_s)

    def true_body_state(self) -> BodyState:
        """The posed body's true joint positions and pelvis attitude."""
        return self.base.body_state()


__all__ = [
    "DEFAULT_PROFILE_PATH",
    "CommandResponse",
    "FreeFloorBase",
    "ResponseModel",
    "ResponsePlant",
    "ResponseProfile",
    "SensorTiming",
    "Sway",
    "SwayAngles",
    "Tracking",
    "integrate_pose2d",
    "load_response_profile",
    "profile_from_dict",
    "profile_to_toml",
    "shipped_odometry_drift",
]
