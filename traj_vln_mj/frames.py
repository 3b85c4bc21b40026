"""RGB-D frames as every source gives them, mujoco-free: :class:`Frame`, the
:class:`FrameSource` protocol, the names of the robot's frame sources (:class:`CameraSource`) and
the 16-bit depth codec of frame folders and RealSense recordings.

Sources: :class:`traj_vln_mj.sensors.MujocoFrames` (simulation), ``realsense.RealsenseFrames``
(a RealSense, live or recorded), ``twin_frames.TwinFrames`` (the DDS twin's frame server);
:mod:`traj_vln_mj.frame_sources` opens a :class:`CameraSource` by name. Depth in memory is float32
z-depth metres along the optical axis, NaN where invalid (``docs/architecture.md``); on disk it is
uint16 depth units (:data:`DEPTH_SCALE` metres each), 0 where invalid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol, runtime_checkable

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.robot.body_state import BodyState

#: Metres per depth unit of a 16-bit depth image (RealSense's default, millimetres).
DEPTH_SCALE = 0.001


class CameraSource(StrEnum):
    """Where deploy and ``recording capture`` get their RGB-D frames (``--camera``)."""

    TWIN = "twin"
    REALSENSE = "realsense"


#: What a frame source asks the robot at capture: its (estimated) body state and odometry pose.
CaptureState = Callable[[], tuple[BodyState, np.ndarray]]


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One RGB-D image of a named camera, with its intrinsics and (where known) its pose.

    ``rgb``: uint8 (H, W, 3); ``depth``: float32 (H, W) z-depth metres, NaN where invalid.
    ``world_T_cam``: the OpenCV optical frame in the world (z up, metres) where the source knows
    it (simulation: the true pose); ``base_T_cam``: the optical frame in the base frame where the
    source knows it (a robot computes it from its joint states). ``time``: seconds on the
    source's clock (simulated time, or the capture time). ``body_state`` and
    ``odometry_pose2d`` (x, y, yaw in the odometry frame): what the robot's estimator reported
    at the capture time (None where the source does not know; the episode loop fills them in
    from the plant when it captures), so a plan made from this frame is deprojected with the
    capture-time ``base_T_cam`` and placed from the capture-time pose.
    """

    camera: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    world_T_cam: np.ndarray | None = None
    base_T_cam: np.ndarray | None = None
    time: float = 0.0
    body_state: BodyState | None = None
    odometry_pose2d: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.depth.shape
        if self.rgb.shape[:2] != (h, w) or (w, h) != (
            self.intrinsics.width,
            self.intrinsics.height,
        ):
            raise ConfigError(
                f"frame {self.camera}: rgb {self.rgb.shape[:2]}, depth {(h, w)} and intrinsics "
                f"{self.intrinsics.width}x{self.intrinsics.height} disagree"
            )


@runtime_checkable
class FrameSource(Protocol):
    """Where the episode loop gets RGB-D :class:`Frame`s: MuJoCo, a RealSense, the DDS twin."""

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the cameras this source gives frames of."""

    def intrinsics(self, camera: str) -> Intrinsics:
        """Intrinsics of ``camera``'s frames."""

    def frame(self, camera: str, *, depth: bool = True) -> Frame:
        """The current frame of ``camera`` (``depth=False``: depth may be all NaN)."""


def depth_to_units(depth_m: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """float metres (NaN invalid) -> uint16 depth units of ``depth_scale`` metres (0: invalid,
    not positive, or beyond the 16-bit range)."""
    with np.errstate(invalid="ignore"):
        units = np.rint(np.asarray(depth_m, dtype=np.float64) / depth_scale)
        bad = ~np.isfinite(units) | (units <= 0) | (units > 65535)
    units[bad] = 0
    return units.astype(np.uint16)


def units_to_depth(units: np.ndarray, depth_scale: float = DEPTH_SCALE) -> np.ndarray:
    """uint16 depth units of ``depth_scale`` metres -> float32 metres, NaN where 0 (no depth)."""
    out = units.astype(np.float32) * np.float32(depth_scale)
    out[units == 0] = np.nan
    return out


__all__ = [
    "DEPTH_SCALE",
    "CameraSource",
    "CaptureState",
    "Frame",
    "FrameSource",
    "depth_to_units",
    "units_to_depth",
]
