"""The paper's two-stage planner conversation, shared by the episode loop and ``replay``.

One :class:`Conversation` per episode (or replay) asks the planner once per call:

1. stage 1: the instruction, up to ``history_count`` earlier forward views sampled uniformly over
   the past (:func:`uniform_history`) and the current forward view; its answer is parsed
   (``STOP``, arrows = turn in place by 15 degrees each, ``↓`` = look down);
2. on ``↓``: the down-looking RGB-D frame is captured and stage 2 asks for a pixel trajectory,
   which is parsed and deprojected with that frame's depth, the BELIEVED intrinsics and the
   ``base_T_cam`` of the capture-time body state (the robot's camera model), then placed in the
   odometry frame from the capture-time odometry pose (:meth:`Conversation.placement_pose`).

Malformed answers are re-asked up to ``max_parse_retries`` times; anything the planner raises
becomes :class:`PlannerRaisedError` (the loop ends the episode as ``planner_error``, replay
records it and goes on): nothing a planner does crashes an episode. Every attempt is recorded in
the one :class:`CallRecord` of the call. What differs between the live loop and a replay
(where frames come from, the simulated latency an attempt takes, the simulator's truth for
privileged planners) is a :class:`ConversationIO`, whose defaults are those of an offline
replay. Frames: ``base`` is the robot's base frame at capture (x forward, y left, z up, metres);
``odom`` its odometry frame.
"""

from __future__ import annotations

import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any, NamedTuple, TypeAlias, TypeVar

import numpy as np

from traj_vln_mj.errors import PlanParseError
from traj_vln_mj.geometry import (
    denormalize_pixels,
    deproject_pixels,
    transform_points,
    world_T_base_from_pose2d,
)
from traj_vln_mj.grammar import LookDown, Stop, Turn, parse_stage1, parse_trajectory
from traj_vln_mj.interrupts import checkpoint
from traj_vln_mj.planners.base import Planner, Privileged, Stage1Request, Stage2Request
from traj_vln_mj.robot.mounts import CameraMount, believed_intrinsics
from traj_vln_mj.sensors import Frame

if TYPE_CHECKING:  # pinocchio is imported where the camera model is built
    from traj_vln_mj.robot.extrinsics import PinocchioCameras

T = TypeVar("T")
Stage1Action: TypeAlias = Stop | Turn | LookDown


class CallOutcome(StrEnum):
    """How one planner call ended (the loop's and the conversation's verdicts)."""

    STOP = "stop"
    """Stage 1 said STOP."""
    TURN = "turn"
    """Stage 1 said turn (the loop turns in place)."""
    TRAJECTORY = "trajectory"
    """Stage 2 gave a deprojected trajectory (the loop executes it)."""
    MOVED = "moved"
    """The loop executed (or, in async planning, started) the trajectory."""
    EMPTY = "empty"
    """Nothing to execute: no valid depth under the trajectory, no down frame, unreachable."""
    PARSE_FAILURE = "parse_failure"
    """An answer stayed malformed after every retry."""
    FELL = "fell"
    """The robot fell while the call was made."""


@dataclass
class CallRecord:
    """Everything about one planner call, as recorded in ``episode.json``.

    Poses are the robot's odometry (x, y, yaw); ``true_pose_*`` the simulator's truth where it
    differs from odometry (None otherwise).
    """

    index: int
    pose_before: list[float]
    stage1_text: str | None = None
    stage1_parsed: str | None = None
    stage2_text: str | None = None
    pixels_norm: list[list[float]] | None = None
    pixels: list[list[float]] | None = None
    waypoints_base: list[list[float]] | None = None
    waypoints_world: list[list[float]] | None = None
    skipped_pixels: int = 0
    executed: str | None = None
    pose_after: list[float] | None = None
    collisions: int = 0
    error: str | None = None
    error_type: str | None = None
    #: The planner's traceback when it raised (the loop keeps going on; this says where it broke).
    error_traceback: str | None = None
    attempts: int = 1
    base_T_cam: list[list[float]] | None = None
    wall_s: dict[str, float] = field(default_factory=dict)
    #: Every planner attempt: stage (1, 2), attempt (from 1), its wall seconds and the latency
    #: the loop let pass for it (simulated seconds; on a robot the wall time itself).
    latency: list[dict[str, float]] = field(default_factory=list)
    #: Times (plant clock, s): the forward capture, the down capture, the answer's arrival,
    #: the execution's start and end (settled, in sync mode).
    capture_time_s: float | None = None
    down_capture_time_s: float | None = None
    answer_time_s: float | None = None
    execution_start_s: float | None = None
    execution_end_s: float | None = None
    #: Mean over the executed waypoints of the robot's waypoint against the truth (m; see
    #: :func:`traj_vln_mj.episode_log.waypoint_error`); None for turn and STOP calls and off
    #: simulation.
    waypoint_error_m: float | None = None
    #: A turn: commanded, settled true yaw change, |error| and peak excursion past it (deg).
    turn: dict[str, float] | None = None
    #: Signed along-track distance (m) of the settled true position past the last waypoint.
    stop_overshoot_m: float | None = None
    # not serialised: the requests the planner was given (for datasets and the video)
    stage1_request: Stage1Request | None = field(default=None, repr=False)
    stage2_request: Stage2Request | None = field(default=None, repr=False)
    down_frame: Frame | None = field(default=None, repr=False)

    _TRANSIENT = ("stage1_request", "stage2_request", "down_frame")

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (requests and frames left out)."""
        out = asdict(replace(self, stage1_request=None, stage2_request=None, down_frame=None))
        for key in self._TRANSIENT:
            out.pop(key)
        return out

    def stage_attempts(self) -> dict[str, int]:
        """Attempts per stage (``{"stage1": n, "stage2": m}``; a stage not asked is absent)."""
        out: dict[str, int] = {}
        for entry in self.latency:
            key = f"stage{int(entry['stage'])}"
            out[key] = max(out.get(key, 0), int(entry["attempt"]))
        return out


class PlannerRaisedError(Exception):
    """The planner raised ``original`` (the loop ends the episode as ``planner_error``)."""

    def __init__(self, original: BaseException) -> None:
        super().__init__(str(original))
        self.original = original


def record_error(record: CallRecord, exc: BaseException) -> None:
    """Write ``exc`` (its type, ``Type: message`` and traceback) into ``record``."""
    record.error_type = type(exc).__name__
    record.error = f"{type(exc).__name__}: {exc}"
    record.error_traceback = "".join(traceback.format_exception(exc, limit=20))


class Waypoints(NamedTuple):
    """A stage-2 trajectory deprojected: ``uv`` (K, 2) pixels with valid depth, ``base`` (K, 3)
    their points in the base frame at capture, ``odom`` (K, 3) the same placed in the odometry
    frame (None when the capture-time pose is unknown), ``down`` the frame it was drawn on and
    ``ok`` (N,) which of the answer's N pixels had valid depth."""

    uv: np.ndarray
    base: np.ndarray
    odom: np.ndarray | None
    down: Frame
    ok: np.ndarray


class Answer(NamedTuple):
    """What a call came to: its ``outcome`` (STOP, TURN, TRAJECTORY, EMPTY, PARSE_FAILURE or
    FELL), the ``forward`` frame asked on, the parsed stage-1 ``action`` and, for TRAJECTORY, the
    deprojected ``waypoints``."""

    outcome: CallOutcome
    forward: Frame | None = None
    action: Stage1Action | None = None
    waypoints: Waypoints | None = None


class ConversationIO(ABC):
    """Where a conversation's frames come from and what an attempt costs.

    A source gives :meth:`capture`; the other defaults are an offline replay's: no truth for
    privileged planners, the planner asked directly, an attempt takes its wall time, no clock,
    the robot never falls. The episode loop
    overrides them (simulated latency, capture from the frame source, the simulator's truth).
    """

    @abstractmethod
    def capture(self, camera: str, *, depth: bool) -> Frame | None:
        """A frame of ``camera`` now, with the capture-time body state and odometry pose
        (None: no such frame; the call then ends EMPTY)."""

    def privileged(self, down: Frame | None, base_T_cam: np.ndarray | None) -> Privileged | None:
        """Simulator truth for privileged planners (None off simulation)."""
        return None

    def answer(self, ask: Callable[[], T]) -> T:
        """Ask the planner (a robot in async planning keeps controlling meanwhile)."""
        return ask()

    def pay_latency(self, call: int, stage: int, attempt: int, wall_s: float) -> float:
        """Let the attempt's latency pass; the seconds it took (default: its wall time)."""
        return wall_s

    def now(self) -> float | None:
        """The plant's clock (s), None without one."""
        return None

    def stopped(self) -> bool:
        """True once the robot fell: the conversation stops asking."""
        return False

    def seen(self, forward: Frame) -> None:
        """Stage 1 was answered on ``forward`` (the loop adds a video frame)."""
        return None  # a replay records no video

    def spent(self, key: str, seconds: float) -> None:
        """``seconds`` of wall time went to ``key`` (``planning``)."""
        return None  # a replay keeps no wall clock


class Conversation:
    """The two-stage conversation of one episode or replay (see the module doc).

    ``cameras``: the robot's camera model (``base_T_cam(camera, body_state)``, believed mounts);
    ``intrinsics_mounts``: the believed mounts whose intrinsics deproject the down frame (None:
    the frame's own, true ones).
    """

    def __init__(
        self,
        planner: Planner,
        io: ConversationIO,
        *,
        instruction: str,
        cameras: PinocchioCameras,
        intrinsics_mounts: Mapping[str, CameraMount] | None,
        forward_camera: str,
        down_camera: str,
        max_parse_retries: int,
    ) -> None:
        self.planner = planner
        self.io = io
        self.instruction = instruction
        self.cameras = cameras
        self.intrinsics_mounts = intrinsics_mounts
        self.forward_camera = forward_camera
        self.down_camera = down_camera
        self.max_parse_retries = max_parse_retries
        self.history: list[np.ndarray] = []
        self.parse_failures = 0

    def call(self, record: CallRecord) -> Answer:
        """Make call ``record.index``: stage 1, and stage 2 on ``↓``; fills ``record``."""
        checkpoint()
        forward = self.io.capture(self.forward_camera, depth=False)
        if forward is None:
            record.error = f"no {self.forward_camera} frame for this call"
            return Answer(CallOutcome.EMPTY)
        record.capture_time_s = float(forward.time)
        req1 = self._stage1_request(record.index, forward)
        record.stage1_request = req1

        def store1(text: str) -> None:
            record.stage1_text = text

        action = self._ask(record, lambda: self.planner.stage1(req1), parse_stage1, store1, 1)
        self.io.seen(forward)
        if self.io.stopped():
            return Answer(CallOutcome.FELL, forward)
        if action is None:
            return Answer(CallOutcome.PARSE_FAILURE, forward)
        record.stage1_parsed = (
            f"Turn({action.steps})" if isinstance(action, Turn) else type(action).__name__
        )
        if isinstance(action, Stop):
            return Answer(CallOutcome.STOP, forward, action)
        if isinstance(action, Turn):
            return Answer(CallOutcome.TURN, forward, action)
        return self._stage2(record, req1, forward, action)

    def _stage1_request(self, index: int, forward: Frame) -> Stage1Request:
        """The stage-1 request on ``forward`` (the history is the views before it)."""
        images = self.planner.images
        current = resize_rgb(forward.rgb, images.rounded(images.current_size))
        hist = [
            resize_rgb(h, images.rounded(images.history_size))
            for h in uniform_history(self.history, images.history_count)
        ]
        self.history.append(forward.rgb)
        return Stage1Request(
            instruction=self.instruction,
            history=tuple(hist),
            current=current,
            call_index=index,
            privileged=self.io.privileged(None, None),
        )

    def _stage2(
        self, record: CallRecord, req1: Stage1Request, forward: Frame, action: LookDown
    ) -> Answer:
        """Capture the down frame, ask stage 2, deproject its trajectory."""
        down = self.io.capture(self.down_camera, depth=True)
        if down is None:
            record.error = f"no {self.down_camera} frame was recorded for this call"
            return Answer(CallOutcome.EMPTY, forward, action)
        record.down_capture_time_s = float(down.time)
        record.down_frame = down
        # the robot's own extrinsic (believed mount, joint states, pelvis attitude) at capture
        base_T_cam = self.cameras.base_T_cam(self.down_camera, down.body_state)
        record.base_T_cam = base_T_cam.tolist()
        images = self.planner.images
        req2 = Stage2Request(
            stage1=req1,
            stage1_answer=record.stage1_text or "",
            down=resize_rgb(down.rgb, images.rounded(images.down_size)),
            privileged=self.io.privileged(down, base_T_cam),
        )
        record.stage2_request = req2
        scale = float(self.planner.coord_scale)

        def store2(text: str) -> None:
            record.stage2_text = text

        uv_norm = self._ask(
            record,
            lambda: self.planner.stage2(req2),
            lambda t: parse_trajectory(t, scale=scale),
            store2,
            2,
        )
        if self.io.stopped():
            return Answer(CallOutcome.FELL, forward, action)
        if uv_norm is None:
            return Answer(CallOutcome.PARSE_FAILURE, forward, action)
        waypoints = self.deproject(record, uv_norm, down, base_T_cam)
        return Answer(CallOutcome.TRAJECTORY, forward, action, waypoints)

    def _ask(
        self,
        record: CallRecord,
        ask: Callable[[], object],
        parse: Callable[[str], T],
        store: Callable[[str], None],
        stage: int,
    ) -> T | None:
        """Ask, parse; retry malformed answers up to ``max_parse_retries`` times.

        Every attempt takes its latency (:meth:`ConversationIO.pay_latency`). Anything the
        planner raises becomes :class:`PlannerRaisedError`; None when the answer stayed
        malformed (``record.error`` says why) or the robot fell meanwhile.
        """
        last_error = ""
        for attempt in range(1, self.max_parse_retries + 2):
            checkpoint()  # a safe point: a signal ends the episode here, its record kept
            text = self._attempt(record, ask, stage, attempt)
            if self.io.stopped():
                return None
            if not isinstance(text, str):
                self.parse_failures += 1
                last_error = f"the planner answered {type(text).__name__}, not text"
                store(repr(text))
                continue
            store(text)
            try:
                return parse(text)
            except PlanParseError as exc:
                self.parse_failures += 1
                last_error = str(exc)
        record.error = f"PlanParseError: {last_error}"
        record.error_type = "PlanParseError"
        return None

    def _attempt(
        self, record: CallRecord, ask: Callable[[], object], stage: int, attempt: int
    ) -> object:
        """One planner attempt, timed and paid for; the planner's raw answer."""
        t0 = time.perf_counter()
        try:
            text = self.io.answer(ask)
        except Exception as exc:  # the planner boundary: nothing it raises crashes the loop
            raise PlannerRaisedError(exc) from exc
        finally:
            elapsed = time.perf_counter() - t0
            self.io.spent("planning", elapsed)
            key = f"stage{stage}"
            record.wall_s[key] = record.wall_s.get(key, 0.0) + elapsed
        seconds = self.io.pay_latency(record.index, stage, attempt, elapsed)
        record.latency.append(
            {"stage": stage, "attempt": attempt, "wall_s": float(elapsed), "latency_s": seconds}
        )
        record.answer_time_s = self.io.now()
        record.attempts = attempt
        return text

    def deproject(
        self, record: CallRecord, uv_norm: np.ndarray, down: Frame, base_T_cam: np.ndarray
    ) -> Waypoints:
        """Normalised pixels -> base-frame points (valid depth only) -> odometry frame."""
        uv = denormalize_pixels(uv_norm, down.intrinsics)
        k_believed = believed_intrinsics(self.intrinsics_mounts, self.down_camera, down.intrinsics)
        pts = deproject_pixels(uv, down.depth, k_believed, base_T_cam)
        ok = np.all(np.isfinite(pts), axis=1)
        record.pixels_norm = uv_norm.tolist()
        record.pixels = uv.tolist()
        record.skipped_pixels = int((~ok).sum())
        pts_base = pts[ok]
        record.waypoints_base = pts_base.tolist()
        pose = self.placement_pose(down)
        pts_odom = None
        if pose is not None:
            # waypoints go into the robot's odometry frame (what it believes the world is),
            # from where it was when it captured the frame
            world_T_base = world_T_base_from_pose2d(*pose)
            pts_odom = transform_points(world_T_base, pts_base) if len(pts_base) else pts_base
            record.waypoints_world = pts_odom.tolist()
        return Waypoints(uv[ok], pts_base, pts_odom, down, ok)

    def placement_pose(self, down: Frame) -> np.ndarray | None:
        """The odometry pose the waypoints are placed from: the down frame's capture-time one
        (a plan made 1.5 s ago is then followed correctly from where the robot is now)."""
        if down.odometry_pose2d is None:
            return None
        return np.asarray(down.odometry_pose2d, dtype=np.float64)


def uniform_history(frames: list[np.ndarray], count: int) -> list[np.ndarray]:
    """``count`` frames sampled uniformly over ``frames`` (fixed count, dynamic interval).

    Fewer frames than ``count`` are returned whole; an empty past gives an empty history.
    """
    if count <= 0 or not frames:
        return []
    if len(frames) <= count:
        return list(frames)
    idx = np.linspace(0, len(frames) - 1, count).round().astype(int)
    return [frames[i] for i in idx]


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an RGB image to ``size`` = (width, height) with area interpolation."""
    import cv2

    if (rgb.shape[1], rgb.shape[0]) == tuple(size):
        return rgb
    return np.asarray(cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA))
