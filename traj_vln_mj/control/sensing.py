"""What the robot's estimator reports of its body: IMU and joint states late and noisy.

On the G1 the pelvis attitude comes from the IMU and the joint positions from the encoders, both
in ``rt/lowstate``; each reaches the robot's logic some time after it was true, with noise, and
a camera frame's timestamp is off the IMU's clock by an offset. :class:`SensorTiming` says by how
much (the ``[sensing]`` section of the response profile, each value with its source or
"assumed"); :class:`BodyEstimator` keeps a short history of the TRUE body states a simulated
plant recorded and gives the estimator's view of any instant: roll and pitch as of
``imu_latency_s`` earlier, joints as of ``joint_latency_s`` earlier (linear interpolation between
the recorded samples), each with its noise drawn once per recorded sample (seeded, so a rerun
gives the same). The truth stays in the plant (``true_body_state``).

Times are the plant's clock (seconds); angles radians (noise given in degrees / radians).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import wrap_angle
from traj_vln_mj.robot.body_state import BodyState

#: Seconds of history kept (longer than any latency plus offset).
HISTORY_S = 1.0


@dataclass(frozen=True, kw_only=True)
class SensorTiming:
    """Latency (s) and noise of the IMU and the joint states, and the camera-IMU time offset.

    ``camera_imu_offset_s``: how much later a camera frame is stamped than it was exposed on the
    IMU's clock: the robot pairs the frame with the body state of that much earlier.
    """

    imu_latency_s: float = 0.0
    imu_noise_deg: float = 0.0
    joint_latency_s: float = 0.0
    joint_noise_rad: float = 0.0
    camera_imu_offset_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in (
            "imu_latency_s",
            "imu_noise_deg",
            "joint_latency_s",
            "joint_noise_rad",
            "camera_imu_offset_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"sensing.{name} must be a finite number >= 0, got {value}")
        if max(self.imu_latency_s, self.joint_latency_s) + self.camera_imu_offset_s > HISTORY_S:
            raise ConfigError(
                f"sensing latencies plus the camera-IMU offset must stay within {HISTORY_S} s"
            )

    @property
    def ideal(self) -> bool:
        """True when the estimator reports the truth exactly."""
        return not any(
            (
                self.imu_latency_s,
                self.imu_noise_deg,
                self.joint_latency_s,
                self.joint_noise_rad,
                self.camera_imu_offset_s,
            )
        )


class BodyEstimator:
    """The estimator's view of recorded true body states (see the module doc)."""

    def __init__(self, timing: SensorTiming | None = None) -> None:
        self.timing = timing or SensorTiming()
        self.reset()

    def reset(self) -> None:
        """Forget the history; the noise restarts from the seed."""
        self._rng = np.random.default_rng(self.timing.seed)
        self._samples: deque[tuple[float, BodyState, BodyState]] = deque()

    def record(self, t: float, truth: BodyState) -> None:
        """The body was ``truth`` at time ``t`` (non-decreasing)."""
        timing = self.timing
        noisy = truth
        if timing.imu_noise_deg > 0 or timing.joint_noise_rad > 0:
            roll, pitch = np.radians(timing.imu_noise_deg) * self._rng.standard_normal(2)
            joints = dict(truth.joint_positions)
            if timing.joint_noise_rad > 0 and joints:
                noise = timing.joint_noise_rad * self._rng.standard_normal(len(joints))
                joints = {k: v + float(n) for (k, v), n in zip(joints.items(), noise, strict=True)}
            noisy = BodyState(
                joint_positions=joints,
                pelvis_roll=truth.pelvis_roll + float(roll),
                pelvis_pitch=truth.pelvis_pitch + float(pitch),
                pelvis_height=truth.pelvis_height,
            )
        if self._samples and t < self._samples[-1][0]:
            self._samples.clear()  # time went back: a new episode
        self._samples.append((float(t), truth, noisy))
        while len(self._samples) > 2 and self._samples[1][0] < t - HISTORY_S:
            self._samples.popleft()

    def truth(self) -> BodyState:
        """The latest recorded true body state."""
        return self._samples[-1][1]

    def view(self, t: float) -> BodyState:
        """What the estimator reports at time ``t`` (at most the latest recorded time)."""
        timing = self.timing
        if timing.ideal:
            return self._samples[-1][1]
        imu = self._at(t - timing.imu_latency_s)
        joints = self._at(t - timing.joint_latency_s)
        return BodyState(
            joint_positions=joints.joint_positions,
            pelvis_roll=imu.pelvis_roll,
            pelvis_pitch=imu.pelvis_pitch,
            pelvis_height=imu.pelvis_height,
        )

    def _at(self, t: float) -> BodyState:
        """The noisy sample at ``t``, interpolated linearly between the two around it."""
        samples = self._samples
        if t <= samples[0][0]:
            return samples[0][2]
        if t >= samples[-1][0]:
            return samples[-1][2]
        times = [s[0] for s in samples]
        k = int(np.searchsorted(times, t, side="right"))
        (t0, _, a), (t1, _, b) = samples[k - 1], samples[k]
        return interpolate_body_state(a, b, 0.0 if t1 <= t0 else (t - t0) / (t1 - t0))


def interpolate_body_state(a: BodyState, b: BodyState, w: float) -> BodyState:
    """``(1 - w) a + w b`` of two body states, joint by joint (``a``'s joints)."""
    joints = {
        name: (1 - w) * value + w * b.joint_positions.get(name, value)
        for name, value in a.joint_positions.items()
    }
    return BodyState(
        joint_positions=joints,
        pelvis_roll=(1 - w) * a.pelvis_roll + w * b.pelvis_roll,
        pelvis_pitch=(1 - w) * a.pelvis_pitch + w * b.pelvis_pitch,
        pelvis_height=(1 - w) * a.pelvis_height + w * b.pelvis_height,
    )


def interpolate_pose2d(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """``(1 - w) a + w b`` of two poses (x, y, yaw), the yaw along the shorter way round."""
    dyaw = wrap_angle(float(b[2] - a[2]))
    yaw = float(a[2]) + w * dyaw
    return np.array(
        [
            (1 - w) * float(a[0]) + w * float(b[0]),
            (1 - w) * float(a[1]) + w * float(b[1]),
            wrap_angle(yaw),
        ]
    )


def bracket(times: list[float], t: float) -> tuple[int, int, float]:
    """Indices of the samples around ``t`` in non-decreasing ``times`` and the weight of the
    later one (outside the range: the nearest sample twice)."""
    if t <= times[0]:
        return 0, 0, 0.0
    if t >= times[-1]:
        return len(times) - 1, len(times) - 1, 0.0
    k = int(np.searchsorted(times, t, side="right"))
    t0, t1 = times[k - 1], times[k]
    return k - 1, k, 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)


__all__ = [
    "HISTORY_S",
    "BodyEstimator",
    "SensorTiming",
    "bracket",
    "interpolate_body_state",
    "interpolate_pose2d",
]
