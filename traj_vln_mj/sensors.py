"""Off-screen RGB-D sensing: MuJoCo cameras -> :class:`Frame` (rgb, depth, intrinsics, pose).

One ``mujoco.Renderer`` is made per image size and reused by every camera of that size (no GL
context per frame); RGB and depth come from the same scene update. Depth is z-depth in metres
along the optical axis (float32); missing depth (nothing hit, beyond the far plane) and depth
outside the sensor's range are NaN. Optional D435-like depth (:class:`DepthNoise`): the stereo
model ``std(z) = z^2 * subpixel / (f_px * baseline)`` with the depth imager's focal length,
spatially correlated, and NaN where stereo fails (occlusion band, depth discontinuities).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import mujoco
import numpy as np

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.frames import CaptureState, Frame
from traj_vln_mj.frames import FrameSource as FrameSource  # re-exported: the loop imports it here
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.gl import require_backend
from traj_vln_mj.robot.model import world_T_cam_mujoco


@dataclass(frozen=True, kw_only=True)
class DepthNoise:
    """Stereo depth like the Intel RealSense D435's (depth imager geometry, not the colour's).

    - Axial noise ``std(z) = z^2 * subpixel / (f * baseline)`` with the DEPTH imager's focal
      length ``focal_px`` at ``reference_width`` (382.6 px at 640x480), scaled with the image
      width (about 17 mm at 2 m for 640 px).
    - Spatially correlated: white noise smoothed by a Gaussian of ``correlation_px`` pixels
      (at ``reference_width``, scaled with the width) and renormalised to unit variance.
    - Invalid pixels (NaN) where stereo fails: the left-imager occlusion band (depth is
      referenced to the left imager; background pixels left of a foreground edge are hidden
      from the right imager, ``baseline`` to the right: a band of ``f_render * baseline *
      (1/z_near - 1/z_far)`` pixels, in the rendered image's own pixels), and pixels whose
      3x3 neighbourhood depth range exceeds ``edge_relative`` of their depth.
    """

    baseline_m: float = 0.05
    subpixel: float = 0.08
    focal_px: float = 382.6
    reference_width: int = 640
    correlation_px: float = 1.5
    occlusion: bool = True
    edge_relative: float = 0.05

    def std(self, z: np.ndarray, f_px: float) -> np.ndarray:
        """Axial standard deviation (metres) at depth ``z`` for focal length ``f_px`` pixels."""
        return z * z * self.subpixel / (f_px * self.baseline_m)

    def focal_for_width(self, width: int) -> float:
        """The depth imager's focal length (pixels) at an image ``width`` pixels wide."""
        return self.focal_px * width / self.reference_width

    def apply(self, z: np.ndarray, rng: np.random.Generator, render_fx: float) -> np.ndarray:
        """Noisy copy of z-depth ``z`` (H, W metres, NaN invalid) rendered with focal length
        ``render_fx`` (pixels): invalid pixels first (from the clean geometry), then noise."""
        from scipy import ndimage

        h, w = z.shape
        out = z.astype(np.float32, copy=True)
        invalid = np.zeros(z.shape, dtype=bool)
        if self.occlusion:
            invalid |= occlusion_band(z, render_fx * self.baseline_m)
        if self.edge_relative > 0:
            filled = np.where(np.isfinite(z), z, 0.0)
            hi = ndimage.maximum_filter(filled, size=3, mode="nearest")
            lo = ndimage.minimum_filter(np.where(np.isfinite(z), z, np.inf), size=3, mode="nearest")
            with np.errstate(invalid="ignore"):
                invalid |= (hi - lo) > self.edge_relative * z
        field = rng.standard_normal(z.shape).astype(np.float32)
        sigma = self.correlation_px * w / self.reference_width
        if sigma > 0:
            field = ndimage.gaussian_filter(field, sigma, mode="reflect")
            field /= max(float(field.std()), 1e-12)
        std = self.std(out, self.focal_for_width(w))
        out = out + field * np.nan_to_num(std).astype(np.float32)
        out[invalid] = np.nan
        return out


def occlusion_band(z: np.ndarray, f_times_baseline: float) -> np.ndarray:
    """Pixels of a left-imager z-depth image (H, W) that the right imager cannot see.

    The right imager sits ``baseline`` to the right (+x of the optical frame): left pixel
    ``u`` appears at ``u - f*B/z`` in the right image; it is occluded when a pixel to its
    right lands at or left of that column (a nearer surface covers it). NaN depth occludes
    nothing. Returns a bool mask (True: occluded).
    """
    h, w = z.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        disparity = np.where(np.isfinite(z) & (z > 0), f_times_baseline / z, 0.0)
    cols = np.arange(w, dtype=np.float64)[None, :]
    right_col = np.where(disparity > 0, cols - disparity, np.inf)
    # smallest right-image column of any pixel strictly to the right of u
    suffix_min = np.minimum.accumulate(right_col[:, ::-1], axis=1)[:, ::-1]
    beyond = np.concatenate([suffix_min[:, 1:], np.full((h, 1), np.inf)], axis=1)
    return (disparity > 0) & (beyond <= right_col + 1e-9)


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
            require_backend()  # the headless GL backend is chosen here, at the first renderer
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
            z = spec.noise.apply(z, self._rng, spec.intrinsics.fx)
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

    Frames are rendered at the data's current state and carry the true ``world_T_cam``; with
    ``state`` (the plant's estimator: body state, odometry) they carry the capture-time state.
    """

    def __init__(
        self, sensors: RgbdSensors, data: mujoco.MjData, state: CaptureState | None = None
    ) -> None:
        self.sensors = sensors
        self.data = data
        self.state = state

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
        """Render ``camera`` now (with the capture-time state where ``state`` is given)."""
        frame = self.sensors.render(self.data, camera, depth=depth)
        if self.state is None:
            return frame
        body, odometry = self.state()
        return dataclasses.replace(
            frame, body_state=body, odometry_pose2d=np.asarray(odometry, dtype=np.float64)
        )
