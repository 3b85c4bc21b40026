"""One recording format for deploy, calibration and replay: RealSense recordings + ``state.jsonl``.

A recording is a folder:

- ``<camera>.db3``: that camera's frames as a RealSense recording (colour rgb8, depth z16 in mm
  aligned to colour, the camera's intrinsics; :class:`~traj_vln_mj.realsense.RealsenseWriter`),
  stamped with the wall clock (epoch seconds x 1000). Frames of a live RealSense, of the DDS twin
  and of any simulated sensor are written the same way.
- ``state.jsonl``: one JSON object per line, in time order: ``wall`` (epoch s), ``time`` (the
  plant's seconds since reset), ``event`` (``reset``: the episode started; ``apply``: after a
  control period; ``frame``: a frame of ``camera`` was taken), ``odometry`` [x, y, yaw] (m, rad,
  the robot's odometry frame), ``joints`` {official joint name: rad}, ``imu`` {``roll``,
  ``pitch``: the pelvis attitude relative to its yaw-only frame, ``yaw``: odometry yaw} (rad),
  ``pelvis_height`` (m), ``command`` [vx, vy, wz] the loop commanded in that period (base frame,
  m/s, rad/s; null outside ``apply``) and, from the SDK base, ``sent`` {``twist``, ``duration``,
  ``code``}: what the base actually sent (capped).
- ``calls.jsonl`` (optional, deploy): every planner request with its wall time and answer
  (:class:`RecordingPlanner`), so replay knows which frames each call was asked on.
- ``mounts.toml`` (optional): the camera mounts the robot believed while recording.
- ``recording.json``: the manifest, written LAST (a folder without it is an unfinished
  recording): ``format``, ``version``, ``cameras`` {name: file}, ``frames`` {name: count},
  ``states``, ``instruction`` (or null), ``source`` (who wrote it), ``created`` (epoch s).

:class:`Recording` reads one and pairs every frame with the state nearest in wall time
(:meth:`Recording.frames`). :func:`record_io` wraps an episode's plant and frame source so the
loop writes one while it runs (``deploy --record DIR``).
"""

from __future__ import annotations

import bisect
import contextlib
import json
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, TextIO

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.control.base import PlantStep
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.sdk_base import SdkBase, SdkBaseConfig
from traj_vln_mj.errors import ConfigError, TrajVlnError, UnknownNameError
from traj_vln_mj.frame_sources import FRAME_SOURCES
from traj_vln_mj.frames import CameraSource, Frame
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.planners.base import Stage1Request, Stage2Request
from traj_vln_mj.realsense import (
    RECORDING_SUFFIX,
    RealsenseFrames,
    RealsenseWriter,
    RecordingEndedError,
    import_realsense,
)
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1

FORMAT = "traj_vln_mj-recording"
VERSION = 1
MANIFEST_FILE = "recording.json"
STATE_FILE = "state.jsonl"
MOUNTS_FILE = "mounts.toml"
CALLS_FILE = "calls.jsonl"
#: The state events (``event`` field of ``state.jsonl``).
EVENTS = ("reset", "apply", "frame")


class RecordingError(TrajVlnError, ValueError):
    """A recording folder is missing, unfinished or malformed."""


@dataclass(frozen=True, kw_only=True)
class StateSample:
    """One line of ``state.jsonl`` (see the module docstring for units and frames)."""

    wall: float
    time: float
    event: str
    odometry: tuple[float, float, float]
    body: BodyState
    command: tuple[float, float, float] | None = None
    sent: dict[str, Any] | None = None
    camera: str | None = None

    def to_json(self) -> dict[str, Any]:
        """The JSON line."""
        out: dict[str, Any] = {
            "wall": self.wall,
            "time": self.time,
            "event": self.event,
            "odometry": list(self.odometry),
            "joints": dict(self.body.joint_positions),
            "imu": {
                "roll": self.body.pelvis_roll,
                "pitch": self.body.pelvis_pitch,
                "yaw": self.odometry[2],
            },
            "pelvis_height": self.body.pelvis_height,
            "command": list(self.command) if self.command is not None else None,
        }
        if self.sent is not None:
            out["sent"] = self.sent
        if self.camera is not None:
            out["camera"] = self.camera
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str = STATE_FILE) -> StateSample:
        """Parse a line (:class:`RecordingError` naming ``where`` when malformed)."""
        try:
            imu = d["imu"]
            return cls(
                wall=float(d["wall"]),
                time=float(d.get("time", 0.0)),
                event=str(d.get("event", "apply")),
                odometry=tuple(float(v) for v in d["odometry"]),  # type: ignore[arg-type]
                body=BodyState(
                    joint_positions={str(k): float(v) for k, v in d.get("joints", {}).items()},
                    pelvis_roll=float(imu["roll"]),
                    pelvis_pitch=float(imu["pitch"]),
                    pelvis_height=float(d["pelvis_height"]),
                ),
                command=tuple(float(v) for v in d["command"]) if d.get("command") else None,  # type: ignore[arg-type]
                sent=d.get("sent"),
                camera=d.get("camera"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(
                f"{where}: malformed state line ({type(exc).__name__}: {exc}); each line needs "
                "wall, odometry, imu {roll, pitch}, pelvis_height"
            ) from None


def sample_plant(
    plant: Any,
    event: str,
    *,
    wall: float | None = None,
    command: tuple[float, float, float] | None = None,
    camera: str | None = None,
) -> StateSample:
    """The plant's state now as a :class:`StateSample` (``sent``: the SDK base's last command)."""
    sent = None
    if event == "apply" and getattr(plant, "sent", None):
        last = plant.sent[-1]
        sent = last.to_json() if hasattr(last, "to_json") else dict(last)
    return StateSample(
        wall=time.time() if wall is None else float(wall),
        time=float(plant.time),
        event=event,
        odometry=tuple(float(v) for v in plant.odometry()),  # type: ignore[arg-type]
        body=plant.body_state(),
        command=command,
        sent=sent,
        camera=camera,
    )


# -- writing --------------------------------------------------------------------------------------


def check_recording_target(folder: str | Path) -> None:
    """Raise :class:`RecordingError` (or the RealSense install error) unless a recording can be
    written into ``folder`` (new or empty); creates nothing."""

    import_realsense()
    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise RecordingError(f"recording folder {folder} exists and is not empty; give a new one")


class RecordingWriter:
    """Writes a recording folder (see the module docstring); :meth:`close` writes the manifest.

    ``folder`` must be new or empty. ``instruction``: the episode's, for replay. ``source``: who
    records (``deploy``, ``twin``, ``calibration``, ...). ``mounts``: a mounts TOML to keep beside
    the frames (the robot's believed mounts).
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        instruction: str | None = None,
        source: str = "unknown",
        mounts: str | Path | None = None,
    ) -> None:
        check_recording_target(folder)  # fail before anything is made
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.instruction, self.source = instruction, source
        self.mounts = Path(mounts) if mounts is not None else None
        self._writers: dict[str, Any] = {}
        self._states = (self.folder / STATE_FILE).open("w", encoding="utf-8")
        self._calls: TextIO | None = None
        self.n_states = 0
        self.closed = False

    def frame(self, frame: Frame, *, wall: float | None = None) -> None:
        """Append ``frame`` to its camera's file, stamped ``wall`` (epoch s, default now)."""

        if frame.camera not in self._writers:
            name = f"{frame.camera}{RECORDING_SUFFIX}"
            if Path(name).name != name or name.startswith("."):
                raise RecordingError(f"camera name {frame.camera!r} cannot name a file")
            self._writers[frame.camera] = RealsenseWriter(self.folder / name)
        self._writers[frame.camera].write(frame, wall=wall)

    def state(self, sample: StateSample) -> None:
        """Append a line to ``state.jsonl`` (flushed: a crash keeps what was recorded)."""
        self._states.write(json.dumps(sample.to_json()) + "\n")
        self._states.flush()
        self.n_states += 1

    def call(
        self, wall: float, stage: int, call: int, answer: str | None, error: str | None = None
    ) -> None:
        """Append a planner request to ``calls.jsonl`` (see :class:`RecordingPlanner`)."""
        if self._calls is None:
            self._calls = (self.folder / CALLS_FILE).open("w", encoding="utf-8")
        calls = self._calls
        line = {"wall": wall, "stage": stage, "call": call, "answer": answer, "error": error}
        calls.write(json.dumps(line) + "\n")
        calls.flush()

    def close(self) -> Path:
        """Finish every camera file, copy the mounts, write ``recording.json``; the folder."""
        if self.closed:
            return self.folder
        self.closed = True
        self._states.close()
        if self._calls is not None:
            self._calls.close()
        files = {}
        for camera, w in self._writers.items():
            path = w.close()
            if path is not None:
                files[camera] = path.name
        mounts = None
        if self.mounts is not None:
            shutil.copyfile(self.mounts, self.folder / MOUNTS_FILE)
            mounts = MOUNTS_FILE
        atomic_write_json(
            self.folder / MANIFEST_FILE,
            {
                "format": FORMAT,
                "version": VERSION,
                "cameras": files,
                "frames": {c: w.count for c, w in self._writers.items() if c in files},
                "states": self.n_states,
                "instruction": self.instruction,
                "source": self.source,
                "mounts": mounts,
                "created": time.time(),
            },
        )
        return self.folder

    def abort(self) -> None:
        """Drop everything written (the folder is removed)."""
        self.closed = True
        self._states.close()
        if self._calls is not None:
            self._calls.close()
        for w in self._writers.values():
            w.abort()
        shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class RecordingPlant:
    """A :class:`~traj_vln_mj.control.base.Plant` that writes a state line after ``reset`` and
    every ``apply``; everything else passes through to ``plant``."""

    def __init__(self, plant: Any, writer: RecordingWriter) -> None:
        self._plant = plant
        self._writer = writer

    def __getattr__(self, name: str) -> Any:
        return getattr(self._plant, name)

    @property
    def time(self) -> float:
        return self._plant.time

    @property
    def collisions(self) -> int:
        return self._plant.collisions

    def reset(self, pose2d: np.ndarray) -> None:
        self._plant.reset(pose2d)
        self._writer.state(sample_plant(self._plant, "reset"))

    def apply(self, twist: Twist, dt: float) -> PlantStep:
        step = self._plant.apply(twist, dt)
        command = tuple(float(v) for v in twist.as_tuple())
        self._writer.state(sample_plant(self._plant, "apply", command=command))  # type: ignore[arg-type]
        return step

    def odometry(self) -> np.ndarray:
        return self._plant.odometry()

    def body_state(self) -> BodyState:
        return self._plant.body_state()


class RecordingFrames:
    """A :class:`~traj_vln_mj.sensors.FrameSource` that writes every frame it gives, with a
    ``frame`` state line of ``plant`` at the same wall time."""

    def __init__(self, frames: Any, writer: RecordingWriter, plant: Any) -> None:
        self._frames = frames
        self._writer = writer
        self._plant = plant

    def __getattr__(self, name: str) -> Any:
        return getattr(self._frames, name)

    @property
    def cameras(self) -> tuple[str, ...]:
        cams = self._frames.cameras
        return tuple(cams() if callable(cams) else cams)

    def intrinsics(self, camera: str) -> Intrinsics:
        return self._frames.intrinsics(camera)

    def frame(self, camera: str, *, depth: bool = True) -> Frame:
        frame = self._frames.frame(camera, depth=depth)
        wall = time.time()
        self._writer.frame(frame, wall=wall)
        self._writer.state(sample_plant(self._plant, "frame", wall=wall, camera=camera))
        return frame


class RecordingPlanner:
    """A planner whose every stage-1 / stage-2 request writes a line of ``calls.jsonl``: ``wall``
    (epoch s when asked), ``stage`` (1 or 2), ``call`` (the call index), ``answer`` (the text, or
    null) and ``error`` (what it raised, or null). Replay takes each call's frames from these
    times (the newest frame of the camera before the request). Everything else passes through."""

    def __init__(self, planner: Any, writer: RecordingWriter) -> None:
        self._planner = planner
        self._writer = writer

    def __getattr__(self, name: str) -> Any:
        return getattr(self._planner, name)

    def _ask(
        self,
        stage: int,
        call: int,
        fn: Callable[[Stage1Request | Stage2Request], str],
        request: Stage1Request | Stage2Request,
    ) -> Any:
        wall = time.time()
        try:
            answer = fn(request)
        except BaseException as exc:
            self._writer.call(wall, stage, call, None, f"{type(exc).__name__}: {exc}")
            raise
        self._writer.call(wall, stage, call, answer if isinstance(answer, str) else repr(answer))
        return answer

    def reset(self, instruction: str) -> None:
        self._planner.reset(instruction)

    def stage1(self, request: Stage1Request) -> str:
        return self._ask(1, int(request.call_index), self._planner.stage1, request)

    def stage2(self, request: Stage2Request) -> str:
        return self._ask(2, int(request.stage1.call_index), self._planner.stage2, request)

    def close(self) -> None:
        self._planner.close()


def record_io(io: Any, writer: RecordingWriter) -> Any:
    """``io`` (an :class:`~traj_vln_mj.episode.EpisodeIO`) whose plant and frames also write
    ``writer``'s recording."""
    plant = RecordingPlant(io.plant, writer)
    return replace(io, plant=plant, frames=RecordingFrames(io.frames, writer, io.plant))


# -- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordedFrame:
    """A recorded frame (``frame.time``: wall epoch s) and the state nearest to it in time
    (None: the recording has no state), ``state_gap``: seconds between the two."""

    frame: Frame
    state: StateSample | None
    state_gap: float


def _json_lines(path: Path) -> Iterator[tuple[str, Any]]:
    """``("<path>:<line>", value)`` of each non-blank line of a JSON-lines file (none when the
    file is absent); :class:`RecordingError` naming the line if one is not JSON."""
    if not path.is_file():
        return
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            value = json.loads(line)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}:{n}: not valid JSON: {exc}") from None
        yield f"{path}:{n}", value


@dataclass
class Recording:
    """A recording folder opened for reading (:meth:`open`)."""

    folder: Path
    manifest: dict[str, Any]
    states: list[StateSample] = field(default_factory=list)
    #: The planner requests of ``calls.jsonl`` in file order (empty when not recorded).
    calls: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def open(cls, folder: str | Path) -> Recording:
        """Read the manifest and ``state.jsonl`` (:class:`RecordingError` if unusable)."""
        folder = Path(folder)
        path = folder / MANIFEST_FILE
        if not folder.is_dir():
            raise RecordingError(f"recording {folder} is not a folder")
        if not path.is_file():
            raise RecordingError(
                f"{folder} is not a finished recording: {MANIFEST_FILE} is missing (written when "
                "the recorder closes)"
            )
        try:
            manifest = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{path}: not valid JSON: {exc}") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise RecordingError(f"{path}: not a {FORMAT} manifest")
        if manifest.get("version") != VERSION:
            raise RecordingError(
                f"{path}: recording version {manifest.get('version')!r}; this reader reads "
                f"{VERSION}"
            )
        for camera, name in manifest.get("cameras", {}).items():
            if not (folder / name).is_file():
                raise RecordingError(f"{folder}: camera {camera!r} file {name} is missing")
        states = [StateSample.from_json(d, at) for at, d in _json_lines(folder / STATE_FILE)]
        states.sort(key=lambda s: s.wall)
        calls: list[dict[str, Any]] = []
        for at, d in _json_lines(folder / CALLS_FILE):
            try:
                calls.append({**d, "wall": float(d["wall"]), "stage": int(d["stage"])})
            except (KeyError, TypeError, ValueError) as exc:
                raise RecordingError(f"{at}: malformed call line: {exc}") from None
        return cls(folder=folder, manifest=manifest, states=states, calls=calls)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names recorded."""
        return tuple(self.manifest.get("cameras", {}))

    @property
    def instruction(self) -> str | None:
        """The instruction the recording was made with (None if not recorded)."""
        return self.manifest.get("instruction")

    @property
    def mounts_path(self) -> Path | None:
        """The mounts TOML kept with the recording, if any."""
        name = self.manifest.get("mounts")
        return self.folder / name if name else None

    def frame_source(self, cameras: tuple[str, ...] | None = None) -> RealsenseFrames:
        """A :class:`~traj_vln_mj.realsense.RealsenseFrames` playing back ``cameras`` (all)."""

        files = self.manifest["cameras"]
        for c in cameras or ():
            if c not in files:
                raise UnknownNameError("recorded camera", c, files)
        chosen = cameras or tuple(files)
        return RealsenseFrames.from_recordings({c: self.folder / files[c] for c in chosen})

    def state_at(self, wall: float) -> tuple[StateSample | None, float]:
        """The state nearest to ``wall`` (epoch s) and the gap (s); (None, inf) without states."""
        if not self.states:
            return None, float("inf")
        walls = [s.wall for s in self.states]
        i = bisect.bisect_left(walls, wall)
        best = min(
            (j for j in (i - 1, i) if 0 <= j < len(walls)), key=lambda j: abs(walls[j] - wall)
        )
        return self.states[best], abs(walls[best] - wall)

    def frames(self, cameras: tuple[str, ...] | None = None) -> Iterator[RecordedFrame]:
        """Every frame of ``cameras`` (default all), merged in time order, each with its state."""

        source = self.frame_source(cameras)
        try:
            heads: dict[str, Frame] = {}
            for c in source.cameras:
                with contextlib.suppress(RecordingEndedError):  # a camera without frames
                    heads[c] = source.frame(c)
            while heads:
                camera = min(heads, key=lambda c: heads[c].time)
                frame = heads[camera]
                try:
                    heads[camera] = source.frame(camera)
                except RecordingEndedError:
                    del heads[camera]
                state, gap = self.state_at(frame.time)
                yield RecordedFrame(frame=frame, state=state, state_gap=gap)
        finally:
            source.close()


# -- capture (python -m traj_vln_mj.recording capture) ---------------------------------------------


@dataclass(kw_only=True)
class CaptureArgs:
    """Record the robot's head and neck cameras, and its state over DDS, into a new recording
    (for extrinsics fit and replay; deploy --record records a whole episode)."""

    out: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="OUT")]
    """The recording folder to write (new or empty)."""
    camera: str = "realsense"
    """Frame source, as deploy's --camera: realsense or twin."""
    realsense: tuple[str, ...] = ()
    """--camera realsense: CAMERA=SERIAL for head and neck."""
    frames_url: str = "http://127.0.0.1:8766"
    """--camera twin: the twin's frame server."""
    count: int = 5
    """Frames per camera."""
    period: float = 0.2
    """Seconds between two frame pairs."""
    iface: str | None = None
    """Also record the robot's joint states, IMU and odometry from DDS on this interface (eth0
    on the robot's network, lo for the twin); without it frames carry no state (stand pose)."""
    domain: int = 0
    """DDS domain id."""
    mounts: Path | None = None
    """Mounts TOML to keep with the recording (the robot's believed mounts)."""


def capture(args: CaptureArgs) -> Path:
    """Write the recording of :class:`CaptureArgs`; returns its folder. Sends nothing to the
    robot (the SDK base runs as a dry run: it only listens)."""

    try:
        source_kind = CameraSource(args.camera)
    except ValueError:
        raise ConfigError(
            f"--camera {args.camera!r}: valid {', '.join(c.value for c in CameraSource)}"
        ) from None
    if args.count < 1 or not args.period >= 0:
        raise ConfigError(
            f"--count must be >= 1 and --period >= 0, got {args.count}, {args.period}"
        )
    check_recording_target(args.out)
    plant = None
    if args.iface is not None:
        plant = SdkBase(SdkBaseConfig(interface=args.iface, domain=args.domain, dry_run=True))
        plant.wait_odometry(2.0)
    frames = FRAME_SOURCES[source_kind](args)
    try:
        with RecordingWriter(
            args.out, source=f"capture ({source_kind.value})", mounts=args.mounts
        ) as writer:
            for i in range(args.count):
                if i:
                    time.sleep(args.period)
                for camera in (G1.NECK_CAMERA, G1.HEAD_CAMERA):
                    frame = frames.frame(camera, depth=True)
                    wall = time.time()
                    writer.frame(frame, wall=wall)
                    if plant is not None:
                        writer.state(sample_plant(plant, "frame", wall=wall, camera=camera))
    finally:
        close = getattr(frames, "close", None)
        if callable(close):
            close()
    return Path(args.out)


def main(argv: list[str] | None = None) -> int:
    """``python -m traj_vln_mj.recording capture OUT ...``: 0 written, 2 bad input."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "capture":
        print("usage: python -m traj_vln_mj.recording capture OUT [--help]", file=sys.stderr)
        return BAD_INPUT_EXIT
    return cli.run(
        CaptureArgs,
        _capture_main,
        argv[1:],
        prog="python -m traj_vln_mj.recording capture",
        signals=cli.Signals.RAISE,
    )


def _capture_main(args: CaptureArgs) -> int:
    print(capture(args))
    return 0


def is_recording(folder: str | Path) -> bool:
    """True when ``folder`` holds a recording manifest."""
    return (Path(folder) / MANIFEST_FILE).is_file()


__all__ = [
    "EVENTS",
    "CaptureArgs",
    "FORMAT",
    "MANIFEST_FILE",
    "STATE_FILE",
    "RecordedFrame",
    "Recording",
    "RecordingError",
    "RecordingFrames",
    "RecordingPlanner",
    "RecordingPlant",
    "RecordingWriter",
    "StateSample",
    "capture",
    "check_recording_target",
    "is_recording",
    "record_io",
    "sample_plant",
]


if __name__ == "__main__":
    raise SystemExit(main())
