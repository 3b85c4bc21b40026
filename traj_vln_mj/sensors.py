"""Off-screen RGB-D sensing: MuJoCo cameras -> :class:`Frame` (rgb, depth, intrinsics, pose).

One ``mujoco.Renderer`` is made per image size and reused by every camera of that size (no GL
context per frame); RGB and depth come from the same scene update. Depth is z-depth in metres
along the optical axis (float32); missing depth (nothing hit, beyond the far plane) and depth
outside the sensor's range are NaN. Optional D435-like axial noise follows the stereo model
``std(z) = z^2 * subpixel / (f_px * baseline)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.robot.model import world_T_cam_mujoco


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One RGB-D image of a named camera, with its intrinsics and (where known) its pose.

    ``rgb``: uint8 (H, W, 3); ``depth``: float32 (H, W) z-depth metres, NaN where invalid.
    ``world_T_cam``: the OpenCV optical frame in the world (z up, metres) where the source knows
    it (simulation: the true pose); ``base_T_cam``: the optical frame in the base frame where the
    source knows it (a robot computes it from its joint states). ``time``: seconds on the
    source's clock (simulated time, or the capture time).
    """

    camera: str
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    world_T_cam: np.ndarray | None = None
    base_T_cam: np.ndarray | None = None
    time: float = 0.0

    def __post_init__(self) -> None:
        h, w = self.depth.shape
        if self.rgb.shape[:2] != (h, w) or (w, h) != (
            self.intrinsics.width,
            self.intrinsics.height,
        ):
            raise ValueError(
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


@dataclass(frozen=True, kw_only=True)
class DepthNoise:
    """Stereo depth noise model (Intel RealSense D435: baseline 0.05 m, subpixel ~0.08)."""

    baseline_m: float = 0.05
    subpixel: float = 0.08

    def std(self, z: np.ndarray, f_px: float) -> np.ndarray:
        """Axial standard deviation (metres) at depth ``z`` for focal length ``f_px`` pixels."""
        return z * z * self.subpixel / (f_px * self.baseline_m)


@dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """What a sensor renders: a MuJoCo camera name, its intrinsics and depth range (metres)."""

    name: str
    intrinsics: Intrinsics
    depth_min: float = 0.05
    depth_max: float = 10.0
    noise: DepthNoise | None = None


@dataclass
class RgbdSensors:
    """Renders RGB-D frames for a fixed set of cameras of one MjModel.

    A thin stateful wrapper: it owns the renderers (one per image size) and a random generator for
    noise; call :meth:`render` after the MjData's kinematics are up to date.
    """

    model: mujoco.MjModel
    cameras: dict[str, CameraSpec]
    seed: int = 0
    _renderers: dict[tuple[int, int], mujoco.Renderer] = field(default_factory=dict, repr=False)
    _cam_ids: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        known = [self.model.camera(i).name for i in range(self.model.ncam)]
        for name in self.cameras:
            cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cam_id < 0:
                raise UnknownNameError("camera", name, known)
            self._cam_ids[name] = cam_id

    def reseed(self, seed: int) -> None:
        """Restart the depth-noise generator (episodes reseed it, so reusing sensors is exact)."""
        self._rng = np.random.default_rng(seed)

    @property
    def names(self) -> tuple[str, ...]:
        """Camera names this sensor set renders."""
        return tuple(self.cameras)

    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height=height, width=width)
        return self._renderers[key]

    def world_T_cam(self, data: mujoco.MjData, name: str) -> np.ndarray:
        """Optical frame of camera ``name`` in the world, from MuJoCo's camera pose."""
        if name not in self._cam_ids:
            raise UnknownNameError("camera", name, self._cam_ids)
        return world_T_cam_mujoco(data, self._cam_ids[name])

    def render(self, data: mujoco.MjData, name: str, *, depth: bool = True) -> Frame:
        """Render camera ``name``: RGB uint8 (H, W, 3) and depth float32 (H, W) metres or NaN."""
        if name not in self.cameras:
            raise UnknownNameError("camera", name, self.cameras)
        spec = self.cameras[name]
        k = spec.intrinsics
        renderer = self._renderer(k.width, k.height)
        renderer.update_scene(data, camera=self._cam_ids[name])
        rgb = renderer.render().copy()
        if depth:
            renderer.enable_depth_rendering()
            try:
                z = renderer.render().astype(np.float32)
            finally:
                renderer.disable_depth_rendering()
            z = self._postprocess_depth(z, spec)
        else:
            z = np.full((k.height, k.width), np.nan, dtype=np.float32)
        return Frame(
            camera=name,
            rgb=rgb,
            depth=z,
            intrinsics=k,
            world_T_cam=self.world_T_cam(data, name),
            time=float(data.time),
        )

    def _postprocess_depth(self, z: np.ndarray, spec: CameraSpec) -> np.ndarray:
        far = self.model.vis.map.zfar * self.model.stat.extent
        z = z.copy()
        z[(z >= 0.999 * far) | ~np.isfinite(z) | (z <= 0)] = np.nan
        if spec.noise is not None:
            std = spec.noise.std(z, spec.intrinsics.fx)
            noise = self._rng.standard_normal(z.shape).astype(np.float32) * np.nan_to_num(std)
            z = z + noise
        with np.errstate(invalid="ignore"):
            z[(z < spec.depth_min) | (z > spec.depth_max)] = np.nan
        return z

    def close(self) -> None:
        """Free the GL contexts."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


class MujocoFrames:
    """:class:`FrameSource` over :class:`RgbdSensors` and the ``MjData`` a plant poses.

    Frames are rendered at the data's current state and carry the true ``world_T_cam``.
    """

    def __init__(self, sensors: RgbdSensors, data: mujoco.MjData) -> None:
        self.sensors = sensors
        self.data = data

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the rendered cameras."""
        return self.sensors.names

    def intrinsics(self, camera: str) -> Intrinsics:
        """Intrinsics of ``camera`` (:class:`UnknownNameError` lists the cameras)."""
        if camera not in self.sensors.cameras:
            raise UnknownNameError("camera", camera, self.sensors.cameras)
        return self.sensors.cameras[camera].intrinsics

    def frame(self, camera: str, *, depth: bool = True) -> Frame:
        """Render ``camera`` now."""
        return self.sensors.render(self.data, camera, depth=depth)
