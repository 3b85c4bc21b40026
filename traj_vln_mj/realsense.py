"""Intel RealSense RGB-D through ``pyrealsense2``: a frame source (live camera or recording) and a
recording writer.

:class:`RealsenseFrames` implements :class:`~traj_vln_mj.frames.FrameSource` and gives the same
:class:`~traj_vln_mj.frames.Frame` the simulated sensors give: ``rgb`` uint8 (H, W, 3), ``depth``
float32 (H, W) z-depth in metres aligned to the colour image (NaN where the camera has no depth),
the colour stream's intrinsics, and ``time`` = the frame's timestamp in seconds (epoch seconds for
a live camera's global-time stamps and for this project's recordings). Each camera name maps to
one device: a live camera (by serial number) or a recording file (``.db3``, or a ROS1 ``.bag``
from older tools).

- Depth is aligned to colour with ``rs.align(rs.stream.color)`` and scaled by the depth sensor's
  depth scale (metres per unit). A stream whose depth already has the colour intrinsics and an
  identity depth-to-colour extrinsic (this project's recordings of rendered frames) is aligned
  already and is passed through unchanged (``rs.align`` would still move pixels at depth edges).
- A recording plays back without a camera, not in real time (every frame, in order):
  ``frame(camera)`` returns that camera's NEXT frame and raises :class:`RecordingEndedError` after
  the last.
- A live camera gives its newest frame.

:class:`RealsenseWriter` writes frames of one camera (rendered or real) to a RealSense recording
through ``rs.software_device`` + ``rs.recorder`` (2.59 writes ROS2 ``.db3``): colour ``rgb8``,
depth ``z16`` in :data:`DEPTH_SCALE` units aligned to colour, the frame's intrinsics, timestamps in
milliseconds of the system clock (``wall`` seconds x 1000).

``pyrealsense2`` is imported lazily; without it (or without the system library ``libusb-1.0-0``)
every entry point fails with one line naming :data:`INSTALL_HINT`.
"""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.atomic import commit
from traj_vln_mj.errors import TrajVlnError, UnknownNameError
from traj_vln_mj.frames import DEPTH_SCALE, Frame, depth_to_units, units_to_depth
from traj_vln_mj.geometry import Intrinsics

#: How to install the RealSense library (the ``g1`` extra carries it).
INSTALL_HINT = (
    "pip install pyrealsense2 (or pip install -e '.[g1]'); it needs the system library "
    "libusb-1.0-0 (apt-get install libusb-1.0-0)"
)
#: Suffix ``rs.recorder`` 2.59 needs (ROS2 bag in one SQLite file).
RECORDING_SUFFIX = ".db3"
#: Recording files the frame source plays back.
PLAYBACK_SUFFIXES = (".db3", ".bag")
#: Seconds without a frame after playback stopped before a recording counts as ended.
_END_QUIET_S = 0.5
#: Frames a playback buffers before its reading thread waits for the consumer.
_BUFFERED = 2


class RealsenseError(TrajVlnError, RuntimeError):
    """pyrealsense2 is missing, or a RealSense device or recording could not be used."""


class RecordingEndedError(RealsenseError):
    """A recording has no more frames of the asked camera."""


def import_realsense() -> Any:
    """The ``pyrealsense2`` module, or :class:`RealsenseError` naming the install command."""
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RealsenseError(
            f"the RealSense library is not importable ({exc}); install it with {INSTALL_HINT}"
        ) from None
    return rs


def realsense_available() -> bool:
    """True when ``pyrealsense2`` imports (tests skip otherwise)."""
    try:
        import_realsense()
    except RealsenseError:
        return False
    return True


# -- conversions (pure) ---------------------------------------------------------------------------


def intrinsics_from_rs(intr: Any) -> Intrinsics:
    """``rs.intrinsics`` (``ppx``/``ppy``: principal point, pixel centres at integers, as
    OpenCV) -> :class:`~traj_vln_mj.geometry.Intrinsics` (pixels)."""
    return Intrinsics(
        fx=float(intr.fx),
        fy=float(intr.fy),
        cx=float(intr.ppx),
        cy=float(intr.ppy),
        width=int(intr.width),
        height=int(intr.height),
    )


def distortion_from_rs(intr: Any) -> tuple[str, tuple[float, ...]]:
    """(model name as :mod:`traj_vln_mj.extrinsics.frames_io` spells it, 5 coefficients)."""
    model = str(intr.model).lower().removeprefix("distortion.")
    return model, tuple(float(c) for c in list(intr.coeffs)[:5])


def _rs_intrinsics(rs: Any, k: Intrinsics) -> Any:
    intr = rs.intrinsics()
    intr.width, intr.height = int(k.width), int(k.height)
    intr.fx, intr.fy, intr.ppx, intr.ppy = float(k.fx), float(k.fy), float(k.cx), float(k.cy)
    intr.model = rs.distortion.none
    intr.coeffs = [0.0] * 5
    return intr


def _colour_array(rs: Any, frame: Any) -> np.ndarray:
    """A colour frame's pixels as RGB uint8 (H, W, 3)."""
    fmt = frame.get_profile().format()
    data = np.asanyarray(frame.get_data())
    if fmt == rs.format.rgb8:
        return data.copy()
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(data[:, :, ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(data[:, :, :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(data[:, :, 2::-1])
    if fmt == rs.format.y8:
        return np.repeat(data[:, :, None], 3, axis=2)
    raise RealsenseError(f"colour format {fmt} is not supported; record rgb8, bgr8, rgba8 or y8")


def _same_intrinsics(a: Any, b: Any) -> bool:
    return (a.width, a.height) == (b.width, b.height) and all(
        math.isclose(getattr(a, n), getattr(b, n), abs_tol=1e-6) for n in ("fx", "fy", "ppx", "ppy")
    )


def _identity_extrinsics(ext: Any) -> bool:
    return np.allclose(np.asarray(ext.rotation), np.eye(3).ravel(), atol=1e-9) and np.allclose(
        np.asarray(ext.translation), 0.0, atol=1e-9
    )


# -- one device -----------------------------------------------------------------------------------


class _Device(ABC):
    """Common part of a live camera and a recording: profiles, intrinsics, frame assembly."""

    rs: Any
    camera: str
    colour_profile: Any
    depth_profile: Any | None
    depth_scale: float
    _align: Any | None

    @abstractmethod
    def close(self) -> None:
        """Stop the device (each kind of device closes its own way)."""

    def _setup_profiles(self, colour_profile: Any, depth_profile: Any | None, scale: float) -> None:
        rs = self.rs
        self.colour_profile = colour_profile.as_video_stream_profile()
        self.depth_profile = depth_profile.as_video_stream_profile() if depth_profile else None
        self.depth_scale = float(scale)
        ci = self.colour_profile.get_intrinsics()
        self.intrinsics = intrinsics_from_rs(ci)
        self.distortion = distortion_from_rs(ci)
        self._align = None
        if self.depth_profile is not None:
            di = self.depth_profile.get_intrinsics()
            try:
                ext = self.depth_profile.get_extrinsics_to(self.colour_profile)
                aligned = _same_intrinsics(ci, di) and _identity_extrinsics(ext)
            except RuntimeError:  # no extrinsics recorded: only equal intrinsics count
                aligned = _same_intrinsics(ci, di)
            if not aligned:
                self._align = rs.align(rs.stream.color)

    @abstractmethod
    def next(self) -> Frame:
        """The next frame (a recording) or the newest (a live camera)."""

    def _to_frame(self, colour: Any, depth: Any | None, frameset: Any | None = None) -> Frame:
        rs = self.rs
        k = self.intrinsics
        rgb = _colour_array(rs, colour)
        if depth is None:
            z = np.full((k.height, k.width), np.nan, dtype=np.float32)
        else:
            if self._align is not None:
                fs = frameset if frameset is not None else self._composite(colour, depth)
                depth = self._align.process(fs).get_depth_frame()
            z = units_to_depth(np.asanyarray(depth.get_data()), self.depth_scale)
        return Frame(
            camera=self.camera,
            rgb=rgb,
            depth=z,
            intrinsics=k,
            time=float(colour.get_timestamp()) / 1000.0,
        )

    def _composite(self, colour: Any, depth: Any) -> Any:
        """A frameset of ``colour`` and ``depth`` (what ``rs.align`` processes)."""
        rs = self.rs
        if not hasattr(self, "_pairer"):
            pair: dict[str, Any] = {}

            def make(_frame: Any, source: Any) -> None:
                source.frame_ready(source.allocate_composite_frame([pair["d"], pair["c"]]))

            self._pair = pair
            self._pairer = rs.processing_block(make)
            self._paired = rs.frame_queue(2)
            self._pairer.start(self._paired)
        self._pair["d"], self._pair["c"] = depth, colour
        self._pairer.invoke(colour)
        return self._paired.wait_for_frame(5000).as_frameset()


class _Live(_Device):
    """A live camera through a pipeline (colour rgb8 + depth z16 at the same size)."""

    def __init__(
        self, rs: Any, camera: str, serial: str | None, *, width: int, height: int, fps: int
    ) -> None:
        self.rs, self.camera = rs, camera
        self.pipe = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(str(serial))
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        try:
            profile = self.pipe.start(cfg)
        except RuntimeError as exc:
            raise RealsenseError(
                f"camera {camera!r}: no RealSense streams {width}x{height}@{fps} from "
                f"{'serial ' + serial if serial else 'any device'}: {exc}"
            ) from None
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self._setup_profiles(
            profile.get_stream(rs.stream.color), profile.get_stream(rs.stream.depth), scale
        )
        self._align = rs.align(rs.stream.color)  # a real camera's depth is never aligned

    def next(self) -> Frame:
        try:
            fs = self.pipe.wait_for_frames(5000)
        except RuntimeError as exc:
            raise RealsenseError(f"camera {self.camera!r}: no frame within 5 s: {exc}") from None
        return self._to_frame(fs.get_color_frame(), fs.get_depth_frame(), fs)  # aligns once

    def close(self) -> None:
        self.pipe.stop()


class _Playback(_Device):
    """A recording played back in order, not in real time, through blocking sensor callbacks
    (the pipeline drops frames while ``set_real_time(False)`` takes effect). The recording has
    ended when playback stopped and no frame came for 0.5 s.
    """

    def __init__(self, rs: Any, camera: str, path: Path) -> None:
        self.rs, self.camera, self.path = rs, camera, path
        if not path.is_file():
            raise RealsenseError(f"camera {camera!r}: recording {path} does not exist")
        self._ctx = rs.context()
        try:
            self._dev = self._ctx.load_device(str(path))
        except RuntimeError as exc:
            raise RealsenseError(f"{path}: not a readable RealSense recording: {exc}") from None
        self._pb = self._dev.as_playback()
        self._pb.set_real_time(False)
        colour = depth = None
        self._sensors: list[tuple[Any, Any]] = []
        for sensor in self._dev.query_sensors():
            for p in sensor.get_stream_profiles():
                if p.stream_type() == rs.stream.color and colour is None:
                    colour = p
                    self._sensors.append((sensor, p))
                elif p.stream_type() == rs.stream.depth and depth is None:
                    depth = p
                    self._sensors.append((sensor, p))
        if colour is None:
            raise RealsenseError(f"{path}: the recording has no colour stream")
        scale = DEPTH_SCALE
        if depth is not None:
            scale = self._dev.first_depth_sensor().get_depth_scale()
        self._setup_profiles(colour, depth, scale)
        self._cond = threading.Condition()
        self._buffer: collections.deque = collections.deque()
        self._flowing = False  # back-pressure only once resume() returned (it waits on frames)
        self._closing = False
        self._started = False
        self._colours: list[Any] = []
        self._depths: list[Any] = []
        self._delivered = 0
        self._ended = False

    def _on_frame(self, frame: Any) -> None:  # playback thread: wait until taken (no drops)
        frame.keep()
        with self._cond:
            self._buffer.append(frame)
            self._cond.notify_all()
            while self._flowing and not self._closing and len(self._buffer) > _BUFFERED:
                self._cond.wait(0.1)

    def _take(self, timeout: float) -> Any | None:
        with self._cond:
            if not self._buffer:
                self._cond.wait(timeout)
            if not self._buffer:
                return None
            frame = self._buffer.popleft()
            self._cond.notify_all()
            return frame

    def _start(self) -> None:
        self._pb.pause()
        for sensor, profile in self._sensors:
            sensor.open(profile)
            sensor.start(self._on_frame)
        self._started = True
        self._pb.resume()
        with self._cond:
            self._flowing = True

    def _pull(self) -> bool:
        """Take one frame from the playback into the buffers; False once the recording ended."""
        rs = self.rs
        quiet_since = None
        while True:
            f = self._take(0.05)
            if f is None:
                if self._pb.current_status() != rs.playback_status.stopped:
                    quiet_since = None
                    continue
                quiet_since = quiet_since or time.monotonic()
                if time.monotonic() - quiet_since > _END_QUIET_S:
                    return False
                continue
            if f.get_profile().stream_type() == rs.stream.depth:
                self._depths.append(f)
            else:
                self._colours.append(f)
            return True

    def _nearest_depth(self, colour: Any, final: bool) -> tuple[bool, Any | None]:
        """(decided, depth frame) for ``colour``: decided once a depth frame at or after it came
        (or the recording ended); the nearest in time is taken, older ones are dropped."""
        if self.depth_profile is None:
            return True, None
        t = colour.get_timestamp()
        later = any(d.get_timestamp() >= t for d in self._depths)
        if not (later or final):
            return False, None
        if not self._depths:
            return True, None
        i = int(np.argmin([abs(d.get_timestamp() - t) for d in self._depths]))
        depth = self._depths[i]
        del self._depths[: i + 1]
        return True, depth

    def next(self) -> Frame:
        if self._ended:
            raise RecordingEndedError(f"camera {self.camera!r}: {self.path} has no more frames")
        if not self._started:
            self._start()
        final = False
        while True:
            if self._colours:
                decided, depth = self._nearest_depth(self._colours[0], final)
                if decided:
                    colour = self._colours.pop(0)
                    self._delivered += 1
                    return self._to_frame(colour, depth)
            if final or not self._pull():
                if final or not self._colours:
                    self._ended = True
                    raise RecordingEndedError(
                        f"camera {self.camera!r}: {self.path} has no more frames "
                        f"({self._delivered} played)"
                    )
                final = True

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._buffer.clear()
            self._cond.notify_all()
        self._colours.clear()
        self._depths.clear()
        if self._started:
            for sensor, _ in self._sensors:
                try:
                    sensor.stop()
                    sensor.close()
                except RuntimeError:
                    pass
            self._started = False


# -- the frame source -----------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class LiveStream:
    """A live camera's stream settings: ``serial`` (None: the only connected device), colour and
    depth ``width`` x ``height`` pixels at ``fps``."""

    serial: str | None = None
    width: int = 640
    height: int = 480
    fps: int = 30


@contextlib.contextmanager
def _closed_on_error() -> Iterator[dict[str, _Device]]:
    """A dict to open devices into: if opening one fails, those already open are closed."""
    devices: dict[str, _Device] = {}
    try:
        yield devices
    except BaseException:
        for d in devices.values():
            d.close()
        raise


class RealsenseFrames:
    """:class:`~traj_vln_mj.frames.FrameSource` over RealSense devices, one per camera name.

    Build with :meth:`from_recordings` (``{camera: file}``) or :meth:`live`
    (``{camera: LiveStream}``). Frames carry no pose (``world_T_cam``/``base_T_cam`` None): the
    robot computes ``base_T_cam`` from its joint states.
    """

    def __init__(self, devices: Mapping[str, _Device]) -> None:
        if not devices:
            raise RealsenseError("a RealSense frame source needs at least one camera")
        self._devices = dict(devices)

    @classmethod
    def from_recordings(cls, files: Mapping[str, str | Path]) -> RealsenseFrames:
        """Play back recordings: ``files`` maps camera names to ``.db3`` / ``.bag`` files."""
        rs = import_realsense()
        with _closed_on_error() as devices:
            for camera, path in files.items():
                path = Path(path)
                if path.suffix not in PLAYBACK_SUFFIXES:
                    raise RealsenseError(
                        f"camera {camera!r}: {path} is not a RealSense recording "
                        f"({' or '.join(PLAYBACK_SUFFIXES)})"
                    )
                devices[camera] = _Playback(rs, camera, path)
        return cls(devices)

    @classmethod
    def live(cls, streams: Mapping[str, LiveStream]) -> RealsenseFrames:
        """Stream live cameras (``{camera: LiveStream}``)."""
        rs = import_realsense()
        with _closed_on_error() as devices:
            for camera, s in streams.items():
                devices[camera] = _Live(
                    rs, camera, s.serial, width=s.width, height=s.height, fps=s.fps
                )
        return cls(devices)

    @classmethod
    def from_serials(
        cls, pairs: tuple[str, ...] | list[str], cameras: tuple[str, ...], **stream: Any
    ) -> RealsenseFrames:
        """Live cameras from ``CAMERA=SERIAL`` words, one for each of ``cameras``
        (:class:`RealsenseError` naming the connected serials when a camera is missing)."""
        import_realsense()
        serials: dict[str, str] = {}
        for word in pairs:
            name, sep, serial = word.partition("=")
            if not sep or not name or not serial:
                raise RealsenseError(f"{word!r}: expected CAMERA=SERIAL, e.g. head=123456789012")
            serials[name] = serial
        missing = [c for c in cameras if c not in serials]
        if missing:
            raise RealsenseError(
                f"name the RealSense of camera(s) {', '.join(missing)} as CAMERA=SERIAL; "
                f"connected: {', '.join(connected_serials()) or 'none'}"
            )
        return cls.live({c: LiveStream(serial=serials[c], **stream) for c in cameras})

    def _device(self, camera: str) -> _Device:
        if camera not in self._devices:
            raise UnknownNameError("camera", camera, self._devices)
        return self._devices[camera]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names."""
        return tuple(self._devices)

    def intrinsics(self, camera: str) -> Intrinsics:
        """The colour stream's intrinsics (pixels) of ``camera`` (aligned depth shares them)."""
        return self._device(camera).intrinsics

    def distortion(self, camera: str) -> tuple[str, tuple[float, ...]]:
        """(distortion model, k1 k2 p1 p2 k3) of ``camera``'s colour stream."""
        return self._device(camera).distortion

    def depth_scale(self, camera: str) -> float:
        """Metres per depth unit of ``camera``."""
        return self._device(camera).depth_scale

    def frame(self, camera: str, *, depth: bool = True) -> Frame:  # noqa: ARG002 - always decoded
        """``camera``'s next frame (recording; :class:`RecordingEndedError` after the last) or
        its newest (live camera)."""
        return self._device(camera).next()

    def close(self) -> None:
        """Stop every stream."""
        for d in self._devices.values():
            d.close()

    def __enter__(self) -> RealsenseFrames:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def connected_serials() -> list[str]:
    """Serial numbers of the RealSense devices connected now."""
    rs = import_realsense()
    return [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]


# -- the writer -----------------------------------------------------------------------------------


class RealsenseWriter:
    """Writes one camera's :class:`Frame`s to a RealSense recording (see the module docstring).

    The file is written under a hidden partial name and renamed into place by :meth:`close`
    (:meth:`abort` removes it): a recording on disk is complete. All frames must share the first
    frame's intrinsics.
    """

    def __init__(self, path: str | Path, *, depth_scale: float = DEPTH_SCALE) -> None:
        self.path = Path(path)
        if self.path.suffix != RECORDING_SUFFIX:
            raise RealsenseError(
                f"{self.path}: RealSense 2.59 records ROS2 bags; name the file *{RECORDING_SUFFIX}"
            )
        self.rs = import_realsense()
        self.depth_scale = float(depth_scale)
        self.partial = self.path.with_name(f".{self.path.stem}.partial{RECORDING_SUFFIX}")
        self.count = 0
        self.intrinsics: Intrinsics | None = None
        self._recorder = None

    def _open(self, k: Intrinsics, camera: str) -> None:
        rs = self.rs
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.partial.exists():
            self.partial.unlink()
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "traj_vln_mj recording")
        dev.register_info(rs.camera_info.serial_number, camera)
        depth_s, colour_s = dev.add_sensor("Depth"), dev.add_sensor("Color")
        streams = []
        for uid, (kind, fmt, bpp) in enumerate(
            ((rs.stream.depth, rs.format.z16, 2), (rs.stream.color, rs.format.rgb8, 3))
        ):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = k.width, k.height, 30, bpp, fmt
            vs.intrinsics = _rs_intrinsics(rs, k)
            streams.append(vs)
        dprof = depth_s.add_video_stream(streams[0])
        cprof = colour_s.add_video_stream(streams[1])
        depth_s.add_read_only_option(rs.option.depth_units, self.depth_scale)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        dprof.register_extrinsics_to(cprof, ext)
        self._dev, self._sensors = dev, (depth_s, colour_s)
        self._profiles = (dprof.as_video_stream_profile(), cprof.as_video_stream_profile())
        self._recorder = rs.recorder(str(self.partial), dev)
        self._sink = rs.frame_queue(1)
        for s, p in zip(self._sensors, (dprof, cprof), strict=True):
            s.open(p)
            s.start(self._sink)
        self.intrinsics = k

    def write(self, frame: Frame, *, wall: float | None = None) -> None:
        """Append ``frame`` (depth metres, NaN = none) stamped ``wall`` epoch seconds (now)."""
        rs = self.rs
        k = frame.intrinsics
        if self._recorder is None:
            self._open(k, frame.camera)
        elif k != self.intrinsics:
            raise RealsenseError(
                f"{self.path}: frame intrinsics {k} differ from the recording's {self.intrinsics}"
            )
        stamp = 1000.0 * (time.time() if wall is None else float(wall))
        units = np.ascontiguousarray(depth_to_units(frame.depth, self.depth_scale))
        rgb = np.ascontiguousarray(frame.rgb, dtype=np.uint8)
        for sensor, profile, pixels, bpp in zip(
            self._sensors, self._profiles, (units, rgb), (2, 3), strict=True
        ):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = pixels, k.width * bpp, bpp
            f.timestamp, f.domain = stamp, rs.timestamp_domain.system_time
            f.frame_number, f.profile = self.count, profile
            sensor.on_video_frame(f)
        self.count += 1

    def _shutdown(self) -> None:
        if self._recorder is None:
            return
        for s in self._sensors:
            s.stop()
            s.close()
        self._recorder = None  # the recorder writes its file when it is released
        self._dev = None
        self._sensors = ()
        self._profiles = ()

    def close(self) -> Path | None:
        """Finish the file and move it into place; returns its path (None: no frame written)."""
        if self._recorder is None:
            return None
        self._shutdown()
        return commit(self.partial, self.path)

    def abort(self) -> None:
        """Drop the partial file."""
        self._shutdown()
        if self.partial.exists():
            self.partial.unlink()


__all__ = [
    "DEPTH_SCALE",
    "INSTALL_HINT",
    "LiveStream",
    "RealsenseError",
    "RealsenseFrames",
    "RealsenseWriter",
    "RecordingEndedError",
    "connected_serials",
    "distortion_from_rs",
    "import_realsense",
    "intrinsics_from_rs",
    "realsense_available",
]
