"""RGB-D calibration frames on disk, as RealSense tools save them; live capture via pyrealsense2.

A frame folder holds:

- ``color.png``: colour image (8-bit, RGB or grey);
- ``depth.png``: 16-bit depth aligned to the colour image, in depth units (millimetres for
  ``depth_scale = 0.001``); 0 = no depth;
- ``intrinsics.json``: the colour stream's intrinsics, either pyrealsense2's ``rs2_intrinsics``
  fields ``{"width", "height", "fx", "fy", "ppx", "ppy", "model", "coeffs"}`` (``cx``/``cy``
  accepted for ``ppx``/``ppy``; ``model``/``coeffs`` optional, default no distortion) or Open3D's
  ``{"width", "height", "intrinsic_matrix": [9 numbers, column-major]}``; optional
  ``"depth_scale"``: metres per depth unit (RealSense, e.g. 0.001) or, if > 1, depth units per
  metre (Open3D, e.g. 1000);
- ``joints.json`` (optional): ``{"joint_name": radians, ...}`` of the robot when it took the frame
  (default: the stand pose);
- ``pelvis.json`` (optional): ``{"roll": rad, "pitch": rad, "height": m}``, the pelvis attitude
  relative to its yaw-only base frame (the IMU's roll and pitch) and its height above the floor
  when the frame was taken (default: upright at the stand height); a walking or standing robot
  on its locomotion controller is not in the kinematic stand pose.

Depth in memory is float32 metres, NaN where invalid (``docs/architecture.md``).

A recording (:mod:`traj_vln_mj.recording`: RealSense ``.db3`` per camera + ``state.jsonl``) gives
a frame the same way, with the joint states and pelvis of the state nearest to it in time
(:func:`read_recorded_frame`).
"""

from __future__ import annotations

import collections
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj_vln_mj.errors import CalibrationError, ConfigError
from traj_vln_mj.extrinsics.outputs import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_png,
    encode_png,
)
from traj_vln_mj.frames import depth_to_units, units_to_depth
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.realsense import RealsenseError
from traj_vln_mj.recording import Recording, RecordingError

COLOR_FILE = "color.png"
DEPTH_FILE = "depth.png"
INTRINSICS_FILE = "intrinsics.json"
JOINTS_FILE = "joints.json"
PELVIS_FILE = "pelvis.json"
_PELVIS_KEYS = ("roll", "pitch", "height")

#: Distortion models whose coefficients are handled (OpenCV / librealsense names).
DISTORTION_MODELS = ("none", "brown_conrady", "opencv", "inverse_brown_conrady")


@dataclass(frozen=True, kw_only=True)
class RgbdFrame:
    """One calibration frame. ``rgb`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres, NaN =
    invalid; ``intrinsics`` of the colour image (pixels); ``model``/``coeffs``: lens distortion
    (k1, k2, p1, p2, k3; zeros = none); ``joints``: joint positions (radians) or None = stand;
    ``source``: where it came from (for messages)."""

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    model: str = "none"
    coeffs: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    joints: dict[str, float] | None = None
    source: str = "<frame>"
    #: Pelvis ``{"roll", "pitch", "height"}`` (rad, rad, m) when the frame was taken, or None.
    pelvis: dict[str, float] | None = None

    @property
    def has_distortion(self) -> bool:
        """True if any distortion coefficient is non-zero."""
        return any(abs(c) > 0 for c in self.coeffs)


def validate_frame(frame: RgbdFrame) -> None:
    """Raise :class:`CalibrationError` if the frame cannot be used (sizes, depth)."""
    rgb, depth, k = frame.rgb, frame.depth, frame.intrinsics
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise CalibrationError(f"{frame.source}: colour image must be (H, W, 3), got {rgb.shape}")
    if depth.ndim != 2:
        raise CalibrationError(f"{frame.source}: depth must be (H, W), got {depth.shape}")
    if rgb.shape[:2] != depth.shape:
        raise CalibrationError(
            f"{frame.source}: colour image is {rgb.shape[1]}x{rgb.shape[0]} but depth is "
            f"{depth.shape[1]}x{depth.shape[0]}; record depth aligned to colour "
            "(rs2.align(rs2.stream.color)) at the same resolution"
        )
    if (k.width, k.height) != (rgb.shape[1], rgb.shape[0]):
        raise CalibrationError(
            f"{frame.source}: intrinsics are for {k.width}x{k.height} but the images are "
            f"{rgb.shape[1]}x{rgb.shape[0]}"
        )
    valid = np.isfinite(depth) & (depth > 0)
    if not np.any(valid):
        raise CalibrationError(
            f"{frame.source}: depth has no valid pixel (all zero or NaN); check the depth stream "
            "and the depth scale"
        )
    if frame.model not in DISTORTION_MODELS:
        raise CalibrationError(
            f"{frame.source}: distortion model {frame.model!r} is not one of "
            f"{', '.join(DISTORTION_MODELS)}"
        )


def undistort_pixels(frame: RgbdFrame, uv: np.ndarray) -> np.ndarray:
    """(N, 2) observed pixels -> ideal pinhole pixels of ``frame.intrinsics`` (no-op without
    distortion). ``brown_conrady``/``opencv``: OpenCV's iterative inverse; ``inverse_brown_conrady``
    (librealsense): the polynomial applied to the normalised observed coordinates."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not frame.has_distortion or len(uv) == 0:
        return uv
    k = frame.intrinsics
    coeffs = np.asarray(frame.coeffs, dtype=np.float64)
    if frame.model in ("brown_conrady", "opencv"):
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), k.K, coeffs, P=k.K)
        return out.reshape(-1, 2)
    k1, k2, p1, p2, k3 = coeffs
    x = (uv[:, 0] - k.cx) / k.fx
    y = (uv[:, 1] - k.cy) / k.fy
    r2 = x * x + y * y
    f = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    ux = x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    uy = y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.stack([ux * k.fx + k.cx, uy * k.fy + k.cy], axis=1)


# --- intrinsics JSON -----------------------------------------------------------------------------

_RS_REQUIRED = ("width", "height", "fx", "fy", "ppx", "ppy")


def _num(data: dict, key: str, where: str) -> float:
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CalibrationError(f"{where}: field {key!r} must be a finite number, got {v!r}")
    return float(v)


def parse_intrinsics_json(
    data: Any, where: str = INTRINSICS_FILE
) -> tuple[Intrinsics, str, tuple[float, ...], float]:
    """(intrinsics, distortion model, 5 coefficients, depth scale in metres per unit)."""
    if not isinstance(data, dict):
        raise CalibrationError(f"{where}: expected a JSON object, got {type(data).__name__}")
    d = dict(data)
    if "ppx" not in d and "cx" in d:
        d["ppx"] = d["cx"]
    if "ppy" not in d and "cy" in d:
        d["ppy"] = d["cy"]
    if "intrinsic_matrix" in d:
        m = d["intrinsic_matrix"]
        if not isinstance(m, list) or len(m) != 9:
            raise CalibrationError(f"{where}: intrinsic_matrix must be 9 numbers (column-major)")
        d.setdefault("fx", m[0])
        d.setdefault("fy", m[4])
        d.setdefault("ppx", m[6])
        d.setdefault("ppy", m[7])
    missing = [k for k in _RS_REQUIRED if k not in d]
    if missing:
        raise CalibrationError(
            f"{where}: missing field(s) {', '.join(missing)}; give pyrealsense2's rs2_intrinsics "
            "fields (width, height, fx, fy, ppx, ppy[, model, coeffs, depth_scale]) or Open3D's "
            "(width, height, intrinsic_matrix[, depth_scale])"
        )
    try:
        width, height = d["width"], d["height"]
        if not (isinstance(width, int) and isinstance(height, int)):
            raise CalibrationError(f"{where}: width and height must be integers (pixels)")
        k = Intrinsics(
            fx=_num(d, "fx", where),
            fy=_num(d, "fy", where),
            cx=_num(d, "ppx", where),
            cy=_num(d, "ppy", where),
            width=width,
            height=height,
        )
    except ConfigError as err:
        raise CalibrationError(f"{where}: {err}") from None
    model = str(d.get("model", "none")).lower().replace(" ", "_")
    model = {"distortion.none": "none", "rs2_distortion_none": "none"}.get(model, model)
    model = model.removeprefix("distortion.")
    coeffs = d.get("coeffs", [0.0] * 5)
    if not isinstance(coeffs, list) or len(coeffs) != 5:
        raise CalibrationError(f"{where}: coeffs must be 5 numbers (k1, k2, p1, p2, k3)")
    coeffs_t = tuple(float(c) for c in coeffs)
    if model not in DISTORTION_MODELS:
        if any(coeffs_t):
            raise CalibrationError(
                f"{where}: distortion model {model!r} is not supported; use one of "
                f"{', '.join(DISTORTION_MODELS)}"
            )
        model = "none"
    scale = float(d.get("depth_scale", 0.001))
    if not (math.isfinite(scale) and scale > 0):
        raise CalibrationError(f"{where}: depth_scale must be > 0, got {scale}")
    if scale > 1.0:  # Open3D: depth units per metre
        scale = 1.0 / scale
    return k, model, coeffs_t, scale


def intrinsics_json(
    k: Intrinsics, *, model: str = "none", coeffs=(0.0,) * 5, depth_scale: float = 0.001
) -> dict[str, Any]:
    """pyrealsense2-style intrinsics dict (see the module docstring)."""
    return {
        "width": k.width,
        "height": k.height,
        "fx": k.fx,
        "fy": k.fy,
        "ppx": k.cx,
        "ppy": k.cy,
        "model": model,
        "coeffs": list(coeffs),
        "depth_scale": depth_scale,
    }


# --- read / write --------------------------------------------------------------------------------


def read_frame(
    folder: str | Path | None = None,
    *,
    color: str | Path | None = None,
    depth: str | Path | None = None,
    intrinsics: str | Path | None = None,
    joints: str | Path | None = None,
) -> RgbdFrame:
    """Read and validate a frame folder (or explicit file paths; see the module docstring)."""
    base = Path(folder) if folder is not None else None

    def pick(given, name):
        if given is not None:
            return Path(given)
        if base is None:
            raise CalibrationError(f"give a frame folder or the {name} file")
        return base / name

    cpath, dpath, kpath = (
        pick(color, COLOR_FILE),
        pick(depth, DEPTH_FILE),
        pick(intrinsics, INTRINSICS_FILE),
    )
    jpath = Path(joints) if joints is not None else (base / JOINTS_FILE if base else None)
    for p in (cpath, dpath, kpath):
        if not p.is_file():
            raise CalibrationError(f"frame file {p} does not exist")
    try:
        kdata = json.loads(kpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{kpath}: not valid JSON: {err}") from None
    k, model, coeffs, scale = parse_intrinsics_json(kdata, str(kpath))
    img = cv2.imread(str(cpath), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CalibrationError(f"{cpath}: not a readable image")
    if img.dtype != np.uint8:
        raise CalibrationError(f"{cpath}: colour must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        rgb = np.repeat(img[:, :, None], 3, axis=2)
    else:
        rgb = np.ascontiguousarray(img[:, :, 2::-1])
    raw = cv2.imread(str(dpath), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CalibrationError(f"{dpath}: not a readable image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise CalibrationError(
            f"{dpath}: depth must be a single-channel 16-bit PNG (depth units, e.g. mm), got "
            f"{raw.dtype} with shape {raw.shape}"
        )
    joint_map = None
    if jpath is not None and jpath.is_file():
        try:
            jdata = json.loads(jpath.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise CalibrationError(f"{jpath}: not valid JSON: {err}") from None
        if not isinstance(jdata, dict):
            raise CalibrationError(f"{jpath}: expected {{joint name: radians}}")
        joint_map = {str(n): float(v) for n, v in jdata.items()}
    ppath = base / PELVIS_FILE if base is not None else None
    pelvis = _read_pelvis(ppath) if ppath is not None and ppath.is_file() else None
    frame = RgbdFrame(
        rgb=rgb,
        depth=units_to_depth(raw, scale),
        intrinsics=k,
        model=model,
        coeffs=coeffs,
        joints=joint_map,
        source=str(base or cpath.parent),
        pelvis=pelvis,
    )
    validate_frame(frame)
    return frame


def write_frame(folder: str | Path, frame: RgbdFrame, *, depth_scale: float = 0.001) -> Path:
    """Write a frame folder (each file atomically; all encoded before the first write)."""
    folder = Path(folder)
    validate_frame(frame)
    color_png = encode_png(frame.rgb)
    depth_png = encode_png(depth_to_units(frame.depth, depth_scale), rgb=False)
    atomic_write_bytes(folder / COLOR_FILE, color_png)
    atomic_write_bytes(folder / DEPTH_FILE, depth_png)
    atomic_write_json(
        folder / INTRINSICS_FILE,
        intrinsics_json(
            frame.intrinsics, model=frame.model, coeffs=frame.coeffs, depth_scale=depth_scale
        ),
    )
    if frame.joints is not None:
        atomic_write_json(folder / JOINTS_FILE, frame.joints)
    if frame.pelvis is not None:
        atomic_write_json(folder / PELVIS_FILE, frame.pelvis)
    return folder


def _read_pelvis(path: Path) -> dict[str, float]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise CalibrationError(f"{path}: not valid JSON: {err}") from None
    if not isinstance(data, dict) or set(data) != set(_PELVIS_KEYS):
        raise CalibrationError(f"{path}: expected {{roll: rad, pitch: rad, height: m}}")
    try:
        out = {k: float(data[k]) for k in _PELVIS_KEYS}
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: roll, pitch and height must be numbers") from None
    if not all(math.isfinite(v) for v in out.values()) or out["height"] <= 0:
        raise CalibrationError(f"{path}: roll, pitch must be finite and height > 0 m, got {out}")
    return out


def capture_realsense(
    folder: str | Path, *, width: int = 640, height: int = 480, fps: int = 30, warmup: int = 30
) -> RgbdFrame:
    """Grab one colour + aligned depth frame from a RealSense camera and write a frame folder.

    Needs ``pyrealsense2`` (``pip install pyrealsense2``); raises :class:`CalibrationError` if it
    is not installed or no camera streams.
    """
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError:
        raise CalibrationError(
            "live capture needs pyrealsense2 (pip install pyrealsense2); or record color.png, "
            "depth.png and intrinsics.json with the RealSense tools and pass --frames FOLDER"
        ) from None
    pipe, cfg = rs.pipeline(), rs.config()
    cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    try:
        profile = pipe.start(cfg)
    except RuntimeError as err:
        raise CalibrationError(f"no RealSense camera streams: {err}") from None
    try:
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        align = rs.align(rs.stream.color)
        for _ in range(max(warmup, 1)):
            frames = align.process(pipe.wait_for_frames())
        c, d = frames.get_color_frame(), frames.get_depth_frame()
        intr = c.profile.as_video_stream_profile().intrinsics
        rgb = np.asanyarray(c.get_data()).copy()
        raw = np.asanyarray(d.get_data()).copy()
    finally:
        pipe.stop()
    k = Intrinsics(
        fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy, width=intr.width, height=intr.height
    )
    model = str(intr.model).lower().removeprefix("distortion.")
    frame = RgbdFrame(
        rgb=rgb,
        depth=units_to_depth(raw, scale),
        intrinsics=k,
        model=model if model in DISTORTION_MODELS else "none",
        coeffs=tuple(float(v) for v in intr.coeffs),
        source="realsense",
    )
    validate_frame(frame)
    folder = Path(folder)
    atomic_write_png(folder / COLOR_FILE, rgb)
    atomic_write_png(folder / DEPTH_FILE, raw.astype(np.uint16), rgb=False)
    atomic_write_json(
        folder / INTRINSICS_FILE,
        intrinsics_json(k, model=frame.model, coeffs=frame.coeffs, depth_scale=scale),
    )
    return frame


def open_recorded_camera(folder: str | Path, camera: str):
    """(recording, distortion model, coefficients) of ``camera`` in a recording
    (:mod:`traj_vln_mj.recording`); a camera it lacks is a :class:`CalibrationError` listing
    its cameras. Raises the recording's own errors for a bad folder."""

    rec = Recording.open(folder)
    if camera not in rec.cameras:
        raise CalibrationError(
            f"recording {folder} has no camera {camera!r}; cameras: {', '.join(rec.cameras)}"
        )
    with rec.frame_source((camera,)) as source:
        model, coeffs = source.distortion(camera)
    return rec, (model if model in DISTORTION_MODELS else "none"), coeffs


def recorded_rgbd_frame(record, model: str, coeffs, source: str) -> RgbdFrame:
    """An :class:`RgbdFrame` of one recorded frame with the joint states and pelvis attitude /
    height of its paired state (None without one)."""
    state = record.state
    return RgbdFrame(
        rgb=record.frame.rgb,
        depth=record.frame.depth,
        intrinsics=record.frame.intrinsics,
        model=model,
        coeffs=coeffs,
        joints=dict(state.body.joint_positions) if state is not None else None,
        source=source,
        pelvis=(
            {
                "roll": state.body.pelvis_roll,
                "pitch": state.body.pelvis_pitch,
                "height": state.body.pelvis_height,
            }
            if state is not None
            else None
        ),
    )


def read_recorded_frame(folder: str | Path, camera: str, index: int = -1) -> RgbdFrame:
    """Frame ``index`` (-1: the last) of ``camera`` in a recording (:mod:`traj_vln_mj.recording`:
    RealSense ``.db3`` + ``state.jsonl``), with the joint states and pelvis attitude / height of
    the state nearest to it in time, as :func:`read_frame` gives a frame folder's."""

    try:
        rec, model, coeffs = open_recorded_camera(folder, camera)
        # keep only the frame asked for (the last -index when counting from the end)
        kept: collections.deque = collections.deque(maxlen=-index if index < 0 else 1)
        count = 0
        for r in rec.frames((camera,)):
            if index < 0 or count == index:
                kept.append(r)
            count += 1
    except (RecordingError, RealsenseError) as err:
        raise CalibrationError(str(err)) from None
    if not -count <= index < count:
        raise CalibrationError(
            f"recording {folder} has {count} {camera} frame(s); frame {index} is not one"
        )
    i = index % count
    frame = recorded_rgbd_frame(
        kept[0], model, coeffs, f"{folder} ({camera} frame {i + 1} of {count})"
    )
    validate_frame(frame)
    return frame
