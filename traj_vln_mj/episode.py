"""The episode loop: the paper's two-stage conversation driving the G1 through a scene.

Per planner call: take the forward (``neck``) frame, give the planner the instruction, up to
``history_count`` earlier forward views sampled uniformly over the past and the current view;
parse its stage-1 answer. ``STOP`` ends the episode, arrows turn in place by 15 degrees each, ``↓``
takes the down-looking (``head``) RGB-D frame and asks stage 2 for a pixel trajectory, which is
parsed, deprojected with the head depth, the robot's BELIEVED intrinsics and its ``base_T_cam``
(joint states + pelvis attitude + believed mount) into base-frame waypoints and executed by the
real-robot follower through the plant.

The loop talks only to an :class:`EpisodeIO`: a :class:`~traj_vln_mj.control.base.Plant` (it
sends twists and reads the robot's odometry and body state), a
:class:`~traj_vln_mj.sensors.FrameSource` and the robot's camera model; the scene (walkable grid,
goal, metrics) exists in simulation only. Metrics read the plant's TRUE pose where the plant
knows it (:class:`~traj_vln_mj.control.base.SimulatedPlant`).

Execution modes (:class:`~traj_vln_mj.planners.base.ExecutionMode`): ``trajectory`` follows the
first ``waypoints_per_call`` waypoints (the paper's best is 1); ``pixel-goal`` takes the final
point as a goal and walks the grid's shortest path to it, at most ``max_moves_per_call`` 0.25 m
moves (the paper's pixel-goal evaluation). How an episode ends is a
:class:`~traj_vln_mj.outcomes.Termination`.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from traj_vln_mj.control.base import CoastingPlant, Plant, PlantKind, PlantStep, SimulatedPlant
from traj_vln_mj.control.coast import CoastPredictor
from traj_vln_mj.control.follower import FollowerConfig, Twist, WaypointFollower, turn_twist
from traj_vln_mj.control.settle import SettleRule
from traj_vln_mj.control.stall import StallConfig, StallDetector
from traj_vln_mj.errors import EpisodeError, PlanParseError, PlantError, UnreachableGoalError
from traj_vln_mj.geometry import (
    denormalize_pixels,
    deproject_pixels,
    invert_transform,
    resample_path,
    transform_points,
    world_T_base_from_pose2d,
    wrap_angle,
)
from traj_vln_mj.grammar import LookDown, Stop, Turn, parse_stage1, parse_trajectory
from traj_vln_mj.grounding import ground_instruction, grounding_record, object_goal
from traj_vln_mj.interrupts import SignalInterrupt, checkpoint
from traj_vln_mj.metrics import EpisodeMetrics, MetricsConfig, compute_metrics, mean_max
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planner_latency import PlannerLatency, parse_planner_latency
from traj_vln_mj.planners.base import (
    ExecutionMode,
    Planner,
    Privileged,
    Stage1Request,
    Stage2Request,
)
from traj_vln_mj.planners.members import complete_planner
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import believed_intrinsics
from traj_vln_mj.sensors import Frame, FrameSource

if TYPE_CHECKING:  # pinocchio is imported where the camera model is built
    from traj_vln_mj.robot.extrinsics import PinocchioCameras

#: Accepted ``execution`` values (kept for callers that list them).
EXECUTION_MODES = tuple(m.value for m in ExecutionMode)


class PlanningMode(StrEnum):
    """When the robot plans (``--planning``)."""

    SYNC = "sync"
    """The paper's loop: stop (zero twist), wait until settled, capture, think, act."""
    ASYNC = "async"
    """At most one call in flight; the robot follows the current plan while the next is made."""


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """Settings of one episode (saved with every run)."""

    max_calls: int = 80
    waypoints_per_call: int = 1
    max_moves_per_call: int = 8
    move_step: float = 0.25
    execution: ExecutionMode = ExecutionMode.AUTO
    max_parse_retries: int = 2
    stuck_calls: int = 12
    stuck_distance: float = 0.25
    max_steps_per_call: int = 200
    forward_camera: str = G1.NECK_CAMERA
    down_camera: str = G1.HEAD_CAMERA
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    #: How the measures are computed (VLN-CE's: fastdtw, 0.25 m path sampling, 3 m success).
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    video_every: int = 4
    seed: int = 0
    #: Seconds a planner attempt takes in simulated time: ``0``, SECONDS,
    #: ``lognormal:MEDIAN:SIGMA``, ``measured`` or ``trace:RUN_DIR`` (:mod:`planner_latency`).
    planner_latency: str = "0"
    planning: PlanningMode = PlanningMode.SYNC
    #: Standing still (before a sync capture, after a turn or a stop).
    settle: SettleRule = field(default_factory=SettleRule)
    #: Turns and stops account for the controller's latency and coast, predicted from the
    #: believed response profile ``believed_response`` (None: the shipped
    #: ``assets/g1/response.toml``); off on the kinematic plant (it has neither).
    coast_prediction: bool = True
    believed_response: str | None = None
    #: Corrections (on odometry, while settling) of a turn or stop that settles off target.
    max_corrections: int = 20

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "execution", ExecutionMode(self.execution))
        except ValueError:
            raise EpisodeError(
                f"execution {self.execution!r} is not one of {', '.join(EXECUTION_MODES)}"
            ) from None
        try:
            object.__setattr__(self, "planning", PlanningMode(self.planning))
        except ValueError:
            valid = ", ".join(m.value for m in PlanningMode)
            raise EpisodeError(f"planning {self.planning!r} is not one of {valid}") from None
        latency = parse_planner_latency(self.planner_latency)
        object.__setattr__(self, "planner_latency", latency.describe())
        object.__setattr__(self, "_latency", latency)

    @property
    def latency(self) -> PlannerLatency:
        """The parsed :attr:`planner_latency`."""
        return self._latency  # type: ignore[attr-defined]
        for name in ("max_calls", "waypoints_per_call", "max_moves_per_call"):
            if getattr(self, name) < 1:
                raise EpisodeError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class EpisodeIO:
    """What the loop drives and reads.

    ``plant``: realises twists, reports odometry and body state. ``frames``: RGB-D frames.
    ``cameras``: the robot's camera model (``base_T_cam(camera, body_state)``), built from
    ``mounts``, the mounts the robot BELIEVES (``believed``: they differ from the rendered truth).
    ``scene``: the simulated scene (walkable grid, objects) or None on a real robot.
    """

    plant: Plant
    frames: FrameSource
    cameras: PinocchioCameras
    mounts: dict
    believed: bool = False
    scene: Any = None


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
    #: :meth:`_Loop._waypoint_error`); None for turn and STOP calls and off simulation.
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
        out = asdict(replace(self, **dict.fromkeys(self._TRANSIENT)))
        for key in self._TRANSIENT:
            out.pop(key)
        return out


@dataclass
class EpisodeResult:
    """The outcome of :func:`run_episode`.

    ``poses``: (N, 4) sim time, x, y, yaw of the TRUE base pose per control period (odometry on a
    plant that knows no truth); ``odometry``: the same for the robot's estimate; ``twists``:
    (M, 4) time, vx, vy, wz of every twist sent.
    """

    termination: Termination
    calls: list[CallRecord]
    poses: np.ndarray
    metrics: EpisodeMetrics | None
    goal: np.ndarray | None
    subgoals: list[list[float]]
    instruction: str
    out_dir: Path | None = None
    timing: dict[str, float] = field(default_factory=dict)
    reference_path: np.ndarray | None = None
    odometry: np.ndarray | None = None
    twists: np.ndarray | None = None
    falls: int = 0
    grounded: list[dict[str, Any]] = field(default_factory=list)
    #: Simulated (or robot) time at the end of every control period in collision, and of a fall.
    collision_times: list[float] = field(default_factory=list)
    fall_times: list[float] = field(default_factory=list)
    #: Simulated time of each contact's onset (``--guard off``; :mod:`traj_vln_mj.control.guard`).
    contact_times: list[float] = field(default_factory=list)
    #: The signal that interrupted the episode (``"SIGINT"``, ``"SIGTERM"``), else None.
    signal: str | None = None


#: Timestamps above this (s) are system-clock epoch times (2001 on), not an episode's clock.
_EPOCH_2001 = 978307200.0


class _Clock:
    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        self.totals[key] = self.totals.get(key, 0.0) + seconds


class _PlannerRaisedError(Exception):
    """Internal: the planner raised ``original`` (ends the episode as ``planner_error``)."""

    def __init__(self, original: BaseException) -> None:
        super().__init__(str(original))
        self.original = original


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
    return cv2.resize(rgb, tuple(size), interpolation=cv2.INTER_AREA)


def reference_through(walkable, start_xy: np.ndarray, waypoints: list[np.ndarray]) -> np.ndarray:
    """Geodesic reference path (N, 2) from ``start_xy`` through ``waypoints`` in order."""
    pieces = []
    start = np.asarray(start_xy, dtype=np.float64)[:2]
    for goal in waypoints:
        piece = np.asarray(walkable.shortest_path(start, np.asarray(goal)[:2]), dtype=np.float64)
        pieces.append(piece if not pieces else piece[1:])
        start = piece[-1]
    return np.concatenate(pieces) if pieces else start[None]


def check_reachable(walkable, start_xy, goal_xy, what: str = "goal") -> None:
    """Raise :class:`UnreachableGoalError` when ``goal_xy`` cannot be walked to from the start."""
    s = np.asarray(start_xy, dtype=np.float64)[:2]
    g = np.asarray(goal_xy, dtype=np.float64)[:2]
    if not walkable.reachable(s, g):
        raise UnreachableGoalError(
            f"{what} ({g[0]:.2f}, {g[1]:.2f}) is unreachable from the start ({s[0]:.2f}, "
            f"{s[1]:.2f}): it lies in another free region (inside a closed box, or a part of the "
            "floor no door leads to); pick a goal the start can walk to"
        )


class GoalSpec(NamedTuple):
    """Where an episode goes: ``goal`` (3,) world m, the ``subgoals`` in order (the goal last),
    the ``instruction`` and, when the instruction was grounded in the scene's objects, the
    ``grounded`` objects (JSON-ready records: label, position, colour, size, room)."""

    goal: np.ndarray
    subgoals: list[np.ndarray]
    instruction: str
    grounded: list[dict[str, Any]]


def resolve_goal(
    scene, *, episode=None, instruction: str | None = None, goal_xy=None, start_xy=None
) -> GoalSpec:
    """The goal from an episode, an explicit goal or grounding the instruction.

    With ``start_xy`` the goal (and every subgoal) must be reachable from it
    (:class:`UnreachableGoalError` otherwise), and grounding picks only objects reachable from it.
    """
    text = instruction if instruction is not None else (episode.instruction if episode else "")
    if not text or not text.strip():
        raise EpisodeError("the instruction is empty; give one, e.g. 'walk to the sofa'")
    walkable = scene.walkable
    if goal_xy is not None:
        g = np.asarray(goal_xy, dtype=np.float64)[:2]
        if not bool(walkable.is_free(g)):
            snapped = walkable.snap(g)
            raise EpisodeError(
                f"goal ({g[0]:.2f}, {g[1]:.2f}) is off the walkable floor; the nearest free point "
                f"is ({snapped[0]:.2f}, {snapped[1]:.2f})"
            )
        goal = np.array([g[0], g[1], 0.0])
        subgoals, grounded = [goal], []
    elif episode is not None and instruction is None:
        goal = np.asarray(episode.goals[0], dtype=np.float64)
        subgoals, grounded = [goal], []
    else:
        rooms = getattr(scene, "rooms", ())
        objects = ground_instruction(
            text, scene.objects, rooms, walkable=walkable, start_xy=start_xy
        )
        subgoals = [object_goal(o, walkable, start_xy) for o in objects]
        goal = subgoals[-1]
        grounded = grounding_record(objects, scene.objects, rooms)
    if start_xy is not None:
        for i, sub in enumerate(subgoals):
            check_reachable(
                walkable, start_xy, sub, "goal" if i == len(subgoals) - 1 else "subgoal"
            )
    return GoalSpec(goal, subgoals, text, grounded)


def run_episode(
    target,
    planner: Planner,
    config: EpisodeConfig | None = None,
    *,
    episode=None,
    instruction: str | None = None,
    start: tuple[float, float, float] | None = None,
    goal: tuple[float, float] | None = None,
    out_dir: str | Path | None = None,
    on_call: Callable[[CallRecord], None] | None = None,
    believed_mounts: dict | None = None,
    progress: Callable[[str], None] | None = None,
    run_config: dict[str, Any] | None = None,
    video: bool = True,
) -> EpisodeResult:
    """Run one episode; write the run folder when ``out_dir`` is given (see :mod:`recorder`).

    ``target``: a scene (a world is built for it), a :class:`~traj_vln_mj.world.World`, or an
    :class:`EpisodeIO` (a plant and frame source without a scene: the real robot, the twin).
    ``planner`` needs ``stage1``, ``stage2``, ``images`` and ``coord_scale``; ``execution``,
    ``reset``, ``close`` and ``name`` are optional (:mod:`traj_vln_mj.planners.members`).
    Ctrl-C ends the episode as ``interrupted`` with its partial record kept.
    """
    from traj_vln_mj.world import World, build_world

    planner = complete_planner(planner)  # a planner missing a required member: refused here
    config = config or EpisodeConfig()
    own_world = not isinstance(target, World | EpisodeIO)
    world = build_world(target, seed=config.seed) if own_world else target
    try:
        if isinstance(world, EpisodeIO):
            io = world
        else:
            io = world.episode_io(believed_mounts)
            world.sensors.reseed(config.seed)  # a reused world gives the same episode
        scene = io.scene
        if scene is not None:
            start_pose = _resolve_start(scene, episode, start)
            spec = resolve_goal(
                scene, episode=episode, instruction=instruction, goal_xy=goal, start_xy=start_pose
            )
            if spec.grounded and progress is not None:
                progress("grounded: " + "; ".join(g["description"] for g in spec.grounded))
        else:
            text = (instruction or "").strip()
            if not text:
                raise EpisodeError("the instruction is empty; give one, e.g. 'walk to the sofa'")
            start_pose, spec = np.zeros(3), GoalSpec(None, [], text, [])
        recorder = None
        if out_dir is not None:
            from traj_vln_mj.recorder import RunRecorder

            recorder = RunRecorder(Path(out_dir), video=video)
        loop = _Loop(
            io,
            planner,
            config,
            spec.instruction,
            spec.goal,
            spec.subgoals,
            recorder,
            on_call,
            progress,
        )
        try:
            result = loop.run(start_pose, episode)
            result.grounded = spec.grounded
        except BaseException:
            if recorder is not None:
                recorder.abort()
            raise
        if recorder is not None:
            result.out_dir = recorder.finish(
                result,
                scene=scene,
                episode=episode,
                config=config,
                run_config=run_config or {},
                planner=planner,
            )
        return result
    finally:
        if own_world:
            world.close()


def _resolve_start(scene, episode, start) -> np.ndarray:
    if start is not None:
        pose = np.asarray(start, dtype=np.float64)
    elif episode is not None:
        pose = np.array([episode.start[0], episode.start[1], episode.start_yaw])
    else:
        pose = np.asarray(scene.default_start, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise EpisodeError(f"start pose must be finite (x, y, yaw), got {pose.tolist()}")
    if not bool(scene.walkable.is_free(pose[:2])):
        snapped = scene.walkable.snap(pose[:2])
        raise EpisodeError(
            f"start ({pose[0]:.2f}, {pose[1]:.2f}) is not on free floor (inside furniture, a wall, "
            f"or outside the floor); the nearest free point is ({snapped[0]:.2f}, {snapped[1]:.2f})"
        )
    return pose


class _Loop:
    """The stateful loop of one episode (see :func:`run_episode`)."""

    def __init__(
        self,
        io: EpisodeIO,
        planner: Planner,
        config: EpisodeConfig,
        instruction: str,
        goal,
        subgoals,
        recorder,
        on_call,
        progress,
    ) -> None:
        self.io = io
        self.plant = io.plant
        self.frames = io.frames
        self.scene = io.scene
        self.planner = planner
        self.config = config
        self.instruction = instruction
        self.goal = goal
        self.subgoals = subgoals
        self.recorder = recorder
        self.on_call = on_call
        self.progress = progress
        self.follower = WaypointFollower(config.follower)
        self.poses: list[tuple[float, float, float, float]] = []
        self.odometry: list[tuple[float, float, float, float]] = []
        self.twists: list[tuple[float, float, float, float]] = []
        self.history: list[np.ndarray] = []
        self.calls: list[CallRecord] = []
        self.parse_failures = 0
        self.falls = 0
        self.fell = False
        self.collision_times: list[float] = []
        self.fall_times: list[float] = []
        self.clock = _Clock()
        self.signal: str | None = None
        mode = config.execution
        if mode is ExecutionMode.AUTO:
            mode = ExecutionMode(planner.execution)
        if mode is ExecutionMode.PIXEL_GOAL and self.scene is None:
            raise EpisodeError(
                "pixel-goal execution walks the simulated scene's shortest path; it needs a "
                "scene (use execution 'trajectory' on a robot)"
            )
        self.mode = mode
        # the truth where the plant knows it (simulation), else its odometry; decided once (a
        # runtime protocol check per control period is not free)
        simulated = isinstance(self.plant, SimulatedPlant)
        self._simulated = simulated
        self._true_pose = self.plant.true_pose2d if simulated else self.plant.odometry
        self.asynchronous = config.planning is PlanningMode.ASYNC
        if not simulated and not config.latency.is_zero:
            raise EpisodeError(
                f"planner latency {config.planner_latency} is simulated time; on a robot the "
                "planner's own time passes (use --planner-latency 0)"
            )
        self.predictor = self._make_predictor()
        if isinstance(self.plant, CoastingPlant):
            self._coast = self.plant.coast
        else:  # a plant without command lapse: a zero twist is the nearest behaviour
            self._coast = lambda dt: self.plant.apply(Twist(), dt)
        self._last_down: tuple[np.ndarray, np.ndarray] | None = None
        self._step_count = 0
        self._waited_until: float | None = None
        self.stall = StallDetector(StallConfig.from_profile())  # control/stall.py (issue 25)
        self.reference: np.ndarray | None = None
        self.episode_reference: np.ndarray | None = None

    def _make_predictor(self) -> CoastPredictor | None:
        cfg = self.config
        if not cfg.coast_prediction or self.plant.kind is PlantKind.KINEMATIC:
            return None
        from traj_vln_mj.control.response import load_response_profile

        return CoastPredictor(load_response_profile(cfg.believed_response))

    # -- top level --------------------------------------------------------------------------------

    def run(self, start_pose: np.ndarray, episode) -> EpisodeResult:
        wall0 = time.perf_counter()
        plant = self.plant
        plant.reset(start_pose)
        if self.predictor is not None:
            self.predictor.reset()
        if episode is not None and self.goal is not None and self._episode_goal(episode):
            self.episode_reference = np.asarray(episode.reference_path, dtype=np.float64)
        self._log_pose()
        termination = Termination.MAX_CALLS
        record: CallRecord | None = None
        try:
            try:
                self.planner.reset(self.instruction)
            except Exception as exc:  # the planner boundary: nothing it raises crashes the loop
                raise _PlannerRaisedError(exc) from exc
            for index in range(self.config.max_calls):
                record = CallRecord(index=index, pose_before=plant.odometry().tolist())
                started = float(plant.time)
                outcome = self._call_guarded(record)
                if outcome is None and self.asynchronous and float(plant.time) <= started:
                    self._pending_step(self.config.follower.dt)  # a call spans >= one period
                self._close_record(record)
                record = None
                if outcome is not None:
                    termination = outcome
                    break
                if self._stuck():
                    termination = Termination.STUCK
                    break
        except _PlannerRaisedError as exc:  # raised by reset()
            termination = Termination.PLANNER_ERROR
            record = CallRecord(index=len(self.calls), pose_before=plant.odometry().tolist())
            self._record_error(record, exc.original)
            self._close_record(record)
        except KeyboardInterrupt as exc:
            termination = Termination.INTERRUPTED
            self.signal = exc.name if isinstance(exc, SignalInterrupt) else "SIGINT"
            if record is not None:
                record.error = f"interrupted ({self.signal})"
                record.error_type = "KeyboardInterrupt"
                self._close_record(record)
        wall = time.perf_counter() - wall0
        self.clock.add("total", wall)
        result = self._result(termination, episode, wall)
        result.signal = self.signal
        return result

    def _call_guarded(self, record: CallRecord) -> Termination | None:
        """One call; the termination it causes, or None to go on."""
        collisions = self.plant.collisions
        try:
            outcome = self._call(record)
            record.collisions = self.plant.collisions - collisions
        except _PlannerRaisedError as exc:
            self._record_error(record, exc.original)
            return Termination.PLANNER_ERROR
        except PlantError as exc:  # the robot link failed: stop here, keep the record
            self._record_error(record, exc)
            return Termination.ROBOT_ERROR
        if self.fell:
            return Termination.FELL
        if self.stall.exhausted:
            return Termination.STALLED
        if outcome == "stop":
            return Termination.STOP
        if outcome == "parse_failure":
            return Termination.PARSE_FAILURE
        return None

    @staticmethod
    def _record_error(record: CallRecord, exc: BaseException) -> None:
        record.error_type = type(exc).__name__
        record.error = f"{type(exc).__name__}: {exc}"
        record.error_traceback = "".join(traceback.format_exception(exc, limit=20))

    def _close_record(self, record: CallRecord) -> None:
        record.pose_after = self._last_odometry().tolist()
        self.calls.append(record)
        if self.on_call is not None:
            self.on_call(record)
        self._report(record)

    def _result(self, termination: Termination, episode, wall: float) -> EpisodeResult:
        poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4)
        metrics = None
        if self.goal is not None and self.scene is not None:
            walkable = self.scene.walkable
            reference = episode.reference_path if episode is not None else None
            if reference is None:
                reference = reference_through(walkable, poses[0, 1:3], self.subgoals)
            self.reference = np.asarray(reference, dtype=np.float64)
            # VLN-CE's measures on the executed base path logged the way a VLN-CE agent logs it:
            # one position per 0.25 m forward step (arc-length resampling, start and end kept)
            measure = self.config.metrics
            positions = poses[:, 1:3]
            if measure.path_sampling_m is not None:
                positions = resample_path(positions, measure.path_sampling_m, include_start=True)
            metrics = compute_metrics(
                positions=positions,
                goal=self.goal,
                geodesic=walkable.geodesic_distance,
                reference_path=np.asarray(reference),
                called_stop=termination == "stop",
                collisions=self.plant.collisions,
                falls=self.falls,
                planner_calls=len(self.calls),
                parse_failures=self.parse_failures,
                wall_time_s=wall,
                sim_time_s=float(self.plant.time),
                dtw=measure.dtw,
                success_distance=measure.success_distance,
                path_sampling_m=measure.path_sampling_m,
            )
            metrics = replace(metrics, **self._call_measures())
        return EpisodeResult(
            termination=termination,
            calls=self.calls,
            poses=poses,
            metrics=metrics,
            goal=self.goal,
            subgoals=[list(map(float, g)) for g in self.subgoals],
            instruction=self.instruction,
            timing=dict(self.clock.totals),
            reference_path=self.reference,
            odometry=np.asarray(self.odometry, dtype=np.float64).reshape(-1, 4),
            twists=np.asarray(self.twists, dtype=np.float64).reshape(-1, 4),
            falls=self.falls,
            collision_times=self.collision_times,
            fall_times=self.fall_times,
            contact_times=list(getattr(self.plant, "contact_times", ())),
        )

    def _call_measures(self) -> dict[str, dict[str, float] | None]:
        """The per-call truth measures pooled over the calls (``{"mean", "max"}`` or None)."""
        turns = [c.turn for c in self.calls if c.turn is not None]
        return {
            "waypoint_error_m": mean_max(c.waypoint_error_m for c in self.calls),
            "turn_error_deg": mean_max(t["error_deg"] for t in turns),
            "turn_overshoot_deg": mean_max(t["overshoot_deg"] for t in turns),
            "stop_overshoot_m": mean_max(c.stop_overshoot_m for c in self.calls),
        }

    def _episode_goal(self, episode) -> bool:
        """True when the goal in use is the episode's own (its reference path then applies)."""
        return bool(np.allclose(np.asarray(episode.goals[0])[:2], self.goal[:2]))

    # -- one planner call -------------------------------------------------------------------------

    def _privileged(self, down: Frame | None = None, base_T_cam=None) -> Privileged:
        return Privileged(
            base_pose2d=self._true_pose(),
            goal=self.goal,
            down_frame=down,
            base_T_cam=base_T_cam,
            scene=self.scene,
            subgoals=tuple(np.asarray(g, dtype=np.float64) for g in self.subgoals),
            reference_path=self.episode_reference,
        )

    def _ask(
        self,
        record: CallRecord,
        ask: Callable[[], str],
        parse: Callable[[str], Any],
        store: Callable[[str], None],
        stage: str,
    ):
        """Ask the planner, parse; retry malformed answers up to ``max_parse_retries`` times.

        Every attempt takes its latency (:attr:`EpisodeConfig.latency`) in simulated time, the
        plant stepping meanwhile (:meth:`_elapse`). Anything the planner raises becomes
        :class:`_PlannerRaisedError` (the episode then ends as ``planner_error``, with the
        exception's type and message recorded).
        """
        last_error = ""
        stage_no = 1 if stage == "stage1" else 2
        for attempt in range(1, self.config.max_parse_retries + 2):
            checkpoint()  # a safe point: a signal ends the episode here, its record kept
            t0 = time.perf_counter()
            try:
                text = self._answer(ask)
            except Exception as exc:  # the planner boundary
                raise _PlannerRaisedError(exc) from exc
            finally:
                elapsed = time.perf_counter() - t0
                self.clock.add("planning", elapsed)
                record.wall_s[stage] = record.wall_s.get(stage, 0.0) + elapsed
            self._pay_latency(record, stage_no, attempt, elapsed)
            record.answer_time_s = float(self.plant.time)
            record.attempts = attempt
            if self.fell:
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

    def _answer(self, ask: Callable[[], str]) -> str:
        """The planner's answer. On a robot in async mode the call runs beside the control
        loop, which keeps following the current plan until the answer is there."""
        if self._simulated or not self.asynchronous:
            return ask()
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner-call")
        try:
            future = pool.submit(ask)
            while not future.done() and not self.fell:
                self._pending_step(self.config.follower.dt)
            return future.result()
        finally:
            pool.shutdown(wait=False)

    def _pay_latency(self, record: CallRecord, stage: int, attempt: int, wall: float) -> None:
        """Let the attempt's latency pass in simulated time and record it."""
        if self._simulated:
            seconds = self.config.latency.seconds_for(
                seed=self.config.seed, call=record.index, stage=stage, attempt=attempt, wall_s=wall
            )
            self._elapse(seconds)
        else:  # a robot: the call took its wall time, which has passed already
            seconds = wall
        record.latency.append(
            {"stage": stage, "attempt": attempt, "wall_s": float(wall), "latency_s": float(seconds)}
        )

    def _capture(self, camera: str, *, depth: bool) -> Frame:
        """A frame of ``camera`` now, carrying the capture time, body state and odometry pose."""
        t0 = time.perf_counter()
        frame = self.frames.frame(camera, depth=depth)
        if frame.body_state is None or frame.odometry_pose2d is None:
            frame = self._with_capture_state(frame)
        self.clock.add("rendering", time.perf_counter() - t0)
        return frame

    def _with_capture_state(self, frame: Frame) -> Frame:
        """``frame`` with the robot's body state and odometry pose at its capture, on the
        plant's clock. A base with a state history (``state_at``: the SDK base) interpolates
        it at the frame's timestamp where that is a system-clock (epoch) time, as RealSense
        frames in the global time domain are (``time_of_epoch`` maps it); otherwise the
        state now."""
        now = float(self.plant.time)
        state_at = getattr(self.plant, "state_at", None)
        if state_at is None:
            return replace(
                frame,
                body_state=self.plant.body_state(),
                odometry_pose2d=self.plant.odometry(),
                time=now,
            )
        t = now
        if frame.time > _EPOCH_2001 and hasattr(self.plant, "time_of_epoch"):
            t = min(now, float(self.plant.time_of_epoch(frame.time)))
        body, pose = state_at(t)
        return replace(frame, body_state=body, odometry_pose2d=pose, time=t)

    def _call(self, record: CallRecord) -> str:
        checkpoint()
        cfg = self.config
        images = self.planner.images
        if not self.asynchronous:
            self._settle()  # the paper's loop: stop, wait until settled, then look
            if self.fell:
                return "fell"
        forward = self._capture(cfg.forward_camera, depth=False)
        record.capture_time_s = float(forward.time)
        current = resize_rgb(forward.rgb, images.rounded(images.current_size))
        hist = [
            resize_rgb(h, images.rounded(images.history_size))
            for h in uniform_history(self.history, images.history_count)
        ]
        self.history.append(forward.rgb)
        req1 = Stage1Request(
            instruction=self.instruction,
            history=tuple(hist),
            current=current,
            call_index=record.index,
            privileged=self._privileged(),
        )
        record.stage1_request = req1

        def store1(text: str) -> None:
            record.stage1_text = text

        action = self._ask(
            record, lambda: self.planner.stage1(req1), parse_stage1, store1, "stage1"
        )
        self._video(forward.rgb)
        if self.fell:
            return "fell"
        if action is None:
            return "parse_failure"
        record.stage1_parsed = (
            type(action).__name__ if not isinstance(action, Turn) else (f"Turn({action.steps})")
        )
        if isinstance(action, Stop):
            record.executed = "stop"
            self.follower.set_waypoints(np.zeros((0, 2)))  # a late STOP ends where it is
            self._settle()
            return "stop"
        if isinstance(action, Turn):
            self.follower.set_waypoints(np.zeros((0, 2)))  # a turn preempts the current plan
            record.executed = f"turn {math.degrees(action.angle_rad):+.0f} deg"
            self._turn(record, action.angle_rad, float(forward.odometry_pose2d[2]))
            return "turn"
        if not isinstance(action, LookDown):  # pragma: no cover - grammar returns only these
            raise EpisodeError(f"unexpected stage-1 action {action!r}")
        down = self._capture(cfg.down_camera, depth=True)
        record.down_capture_time_s = float(down.time)
        record.down_frame = down
        # the robot's own extrinsic (believed mount, joint states, pelvis attitude) at capture
        base_T_cam = self.io.cameras.base_T_cam(cfg.down_camera, down.body_state)
        record.base_T_cam = base_T_cam.tolist()
        req2 = Stage2Request(
            stage1=req1,
            stage1_answer=record.stage1_text or "",
            down=resize_rgb(down.rgb, images.rounded(images.down_size)),
            privileged=self._privileged(down, base_T_cam),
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
            "stage2",
        )
        if self.fell:
            return "fell"
        if uv_norm is None:
            return "parse_failure"
        return self._execute_trajectory(record, uv_norm, down, base_T_cam)

    def _placement_pose(self, down: Frame) -> np.ndarray:
        """The odometry pose the waypoints are placed from: the down frame's capture-time one
        (a plan made 1.5 s ago is then followed correctly from where the robot is now)."""
        return np.asarray(down.odometry_pose2d, dtype=np.float64)

    def _execute_trajectory(
        self, record: CallRecord, uv_norm: np.ndarray, down: Frame, base_T_cam: np.ndarray
    ) -> str:
        cfg = self.config
        uv = denormalize_pixels(uv_norm, down.intrinsics)
        believed = self.io.mounts if self.io.believed else None
        k_believed = believed_intrinsics(believed, cfg.down_camera, down.intrinsics)
        pts_base = deproject_pixels(uv, down.depth, k_believed, base_T_cam)
        ok = np.all(np.isfinite(pts_base), axis=1)
        record.pixels_norm = uv_norm.tolist()
        record.pixels = uv.tolist()
        record.skipped_pixels = int((~ok).sum())
        pts_base = pts_base[ok]
        uv_ok = uv[ok]
        # waypoints go into the robot's odometry frame (what it believes the world is), from
        # where it was when it captured the frame
        world_T_base = world_T_base_from_pose2d(*self._placement_pose(down))
        pts_world = transform_points(world_T_base, pts_base) if len(pts_base) else pts_base
        record.waypoints_base = pts_base.tolist()
        record.waypoints_world = pts_world.tolist()
        self._last_down = (down.rgb, uv_ok)
        if len(pts_world) == 0:
            record.executed = "nothing (no valid depth under the trajectory)"
            return "empty"
        if self.mode is ExecutionMode.PIXEL_GOAL:
            targets = self._pixel_goal_moves(pts_world[-1, :2])
            if targets is None:
                record.executed = "nothing executed: unreachable"
                return "empty"
            record.executed = f"pixel-goal: {len(targets)} moves"
            measured = (uv_ok[-1:], pts_world[-1:, :2])
        else:
            count = len(pts_world) if self.asynchronous else cfg.waypoints_per_call
            targets = pts_world[:count, :2]
            if self.scene is not None and not all(
                self.scene.walkable.reachable(self.plant.odometry()[:2], t) for t in targets
            ):
                record.executed = "nothing executed: unreachable"
                return "empty"
            record.executed = f"trajectory: {len(targets)} of {len(pts_world)} waypoints"
            measured = (uv_ok[: len(targets)], targets)
        record.execution_start_s = float(self.plant.time)
        record.waypoint_error_m = self._waypoint_error(down, *measured)
        if self.asynchronous:  # follow it while the next call is made
            self.follower.set_waypoints(targets)
            return "moved"
        start_true = self._true_pose()
        start_odometry = self.plant.odometry()
        stalls = self.stall.stalls
        self._follow(targets)
        if self.stall.stalls > stalls:
            record.executed += "; stalled: the robot did not move (stopped)"
        self._settle()
        record.execution_end_s = float(self.plant.time)
        record.stop_overshoot_m = self._stop_overshoot(start_true, start_odometry, targets)
        return "moved"

    def _waypoint_error(self, down: Frame, uv: np.ndarray, robot_xy: np.ndarray) -> float | None:
        """Mean over the executed waypoints of the robot's waypoint against the truth (m).

        Each waypoint as the robot will follow it, relative to its odometry pose now (the
        execution's start), against the same pixel deprojected on the same depth map with the
        TRUE camera pose at capture and the true intrinsics, relative to the TRUE pose now;
        horizontal distance. None off simulation (no true camera pose).
        """
        if not self._simulated or down.world_T_cam is None or len(uv) == 0:
            return None
        truth_world = deproject_pixels(uv, down.depth, down.intrinsics, down.world_T_cam)
        true_T = invert_transform(world_T_base_from_pose2d(*self._true_pose()))
        odo_T = invert_transform(world_T_base_from_pose2d(*self.plant.odometry()))
        robot = np.column_stack([robot_xy, np.zeros(len(robot_xy))])
        a = transform_points(odo_T, robot)[:, :2]
        b = transform_points(true_T, truth_world)[:, :2]
        err = np.linalg.norm(a - b, axis=1)
        return float(np.mean(err)) if np.all(np.isfinite(err)) else None

    def _stop_overshoot(
        self, start_true: np.ndarray, start_odometry: np.ndarray, targets: np.ndarray
    ) -> float | None:
        """Signed along-track distance (m) of the settled TRUE position past the last waypoint
        (mapped into the true frame through the poses at the execution's start)."""
        if not self._simulated or len(targets) == 0:
            return None
        true_T_odo = world_T_base_from_pose2d(*start_true) @ invert_transform(
            world_T_base_from_pose2d(*start_odometry)
        )
        pts = transform_points(true_T_odo, np.column_stack([targets, np.zeros(len(targets))]))
        goal = pts[-1, :2]
        before = pts[-2, :2] if len(pts) > 1 else np.asarray(start_true[:2])
        track = goal - before
        norm = float(np.linalg.norm(track))
        if norm < 1e-6:
            return None
        return float((self._true_pose()[:2] - goal) @ (track / norm))

    def _pixel_goal_moves(self, goal_xy: np.ndarray) -> np.ndarray | None:
        """The shortest-path follower of the paper's pixel-goal evaluation (Habitat's): at most
        ``max_moves_per_call`` moves of ``move_step`` m; None when the goal is unreachable."""
        walkable = self.scene.walkable
        here = self.plant.odometry()[:2]
        goal = walkable.snap(goal_xy)
        if not walkable.reachable(here, goal):
            return None
        path = walkable.shortest_path(here, goal)
        cfg = self.config
        return resample_path(np.asarray(path), cfg.move_step)[: cfg.max_moves_per_call]

    # -- execution through the real-robot controller ----------------------------------------------

    def _follow(self, targets: np.ndarray) -> None:
        """Follow ``targets`` (odometry frame); with a predictor, stop so the robot comes to rest
        on the last one, settle, and correct on odometry up to ``max_corrections`` times."""
        self.stall.reset_call()
        for attempt in range(self.config.max_corrections + 1):
            if attempt and (self.fell or not self._off_target(targets[-1])):
                return
            self.follower.set_waypoints(targets if not attempt else targets[-1:])
            for _ in range(self.config.max_steps_per_call):
                odometry = self.plant.odometry()
                twist = self.follower.step(odometry)
                if twist is not None and self._on_last_waypoint():
                    twist = self._stop_in_time(twist, odometry, targets[-1])
                if twist is None:
                    break
                if not self._apply(twist):
                    return
            if self.predictor is None:
                return
            self._settle()

    def _on_last_waypoint(self) -> bool:
        f = self.follower
        return self.predictor is not None and f.reached == len(f.waypoints) - 1

    def _off_target(self, goal_xy: np.ndarray) -> bool:
        off = float(np.linalg.norm(np.asarray(goal_xy) - self.plant.odometry()[:2]))
        return off > self.config.follower.reach_tolerance

    def _stop_in_time(
        self, twist: Twist, odometry: np.ndarray, goal_xy: np.ndarray
    ) -> Twist | None:
        """``twist`` when the robot, sending it once more, still comes to rest before the goal;
        a slower one that rests on it; None (stop now) when resting now already reaches it.
        Along-track distances in the base frame now."""
        x, y, yaw = (float(v) for v in odometry)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = float(goal_xy[0]) - x, float(goal_xy[1]) - y
        fx, fy = c * dx + s * dy, -s * dx + c * dy
        dist = math.hypot(fx, fy)
        if dist < 1e-6:
            return None
        u = np.array([fx, fy]) / dist
        dt = self.config.follower.dt

        def rest(scale: float) -> float:
            t = Twist(twist.vx * scale, twist.vy * scale, twist.wz) if scale > 0 else None
            return float(self.predictor.rest_after(t, dt)[:2] @ u)

        if rest(1.0) <= dist:
            return twist
        if rest(0.0) >= dist - 0.01:
            return None
        return self._scaled(twist, rest, dist, lambda t, k: Twist(t.vx * k, t.vy * k, t.wz))

    @staticmethod
    def _scaled(twist: Twist, rest: Callable[[float], float], goal: float, make) -> Twist:
        """The twist scaled by the factor in [0, 1] whose predicted rest is ``goal`` (bisection)."""
        lo, hi = 0.0, 1.0
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            if rest(mid) > goal:
                hi = mid
            else:
                lo = mid
        return make(twist, lo)

    def _turn(self, record: CallRecord, angle: float, from_yaw: float) -> None:
        """Turn by ``angle`` from the capture-time odometry yaw ``from_yaw``; settle; record the
        settled true yaw change and the peak excursion past the target."""
        record.execution_start_s = float(self.plant.time)
        true0 = float(self._true_pose()[2])
        true_target = true0 + angle + wrap_angle(from_yaw - float(self.plant.odometry()[2]))
        first = len(self.poses)
        target = from_yaw + angle
        self._turn_once(target)
        if self.predictor is None:
            self._settle()
        else:
            self._hold_yaw(target, self._turn_tolerance(angle))
        record.execution_end_s = float(self.plant.time)
        if not self._simulated:
            return
        yaws = np.unwrap(np.asarray(self.poses[first - 1 :], dtype=np.float64)[:, 3])
        yaws = yaws - yaws[0] + true0
        sign = 1.0 if angle >= 0 else -1.0
        overshoot = max(0.0, float(np.max(sign * (yaws - true_target))))
        settled = float(yaws[-1] - true0)
        commanded = true_target - true0
        record.turn = {
            "commanded_deg": math.degrees(commanded),
            "settled_deg": math.degrees(settled),
            "error_deg": abs(math.degrees(settled - commanded)),
            "overshoot_deg": math.degrees(overshoot),
        }

    def _hold_yaw(self, target: float, tolerance: float) -> None:
        """Settle with a steady heading, then, while the settled odometry yaw is more than
        ``tolerance`` (rad) off ``target`` (the robot coasted otherwise than believed, or its
        pelvis settled back over its feet), turn again and settle again, at most
        ``max_corrections`` times. A correction is predicted as the turn itself until one
        fails to halve the error (the robot responds otherwise than believed) or the body
        touched something; from then on corrections are slow timed turns on odometry
        (:meth:`_correct_yaw`); a slow correction that touches ends the corrections."""
        corrections, last = 0, None  # last: the error before the last correction
        touches = len(self.collision_times)
        slow = blocked = False
        gain = 1.0  # settled yaw change per commanded slow-turn angle, as last observed
        while not self.fell:
            self._settle_heading(tolerance)
            err = wrap_angle(target - float(self.plant.odometry()[2]))
            if abs(err) <= tolerance or blocked or corrections >= self.config.max_corrections:
                return
            if last is not None and abs(err) > 0.5 * abs(last):
                if slow:  # the last slow turn did too little (or too much): rescale the next
                    observed = gain * (last - err) / last  # settled change per commanded
                    gain = min(1.5, max(0.3, 0.5 * gain, min(2.0 * gain, observed)))
                slow = True
            slow = slow or len(self.collision_times) > touches
            corrections += 1
            last = err
            if slow:
                before = len(self.collision_times)
                self._correct_yaw(err / gain)
                blocked = len(self.collision_times) > before
            else:
                self._turn_once(target)

    def _settle_heading(self, tolerance: float) -> None:
        """Send zero twists until settled with the heading steady within a quarter of
        ``tolerance`` (rad), at most twice the settle rule's ``max_wait_s`` (a G1's pelvis settles
        over its feet for a few seconds after a turn, the last degree slower than ``yaw_rate``)."""
        rule = self.config.settle
        dt = self.config.follower.dt
        waited = 0.0
        while not self.fell and waited < 2.0 * rule.max_wait_s - 1e-9:
            rows = self.odometry[-200:]
            if rule.settled(rows) and rule.heading_steady(rows, 0.25 * tolerance):
                break
            self._apply(Twist())
            waited += dt
        self._waited_until = self.plant.time

    def _correct_yaw(self, angle: float) -> None:
        """Turn ``angle`` (rad) slowly, open loop: just above the believed dead band for as
        many control periods as that rate needs (at least one); the settled odometry judges it.
        A short turn on odometry would stop before the feet move (the pelvis twists over them
        and settles back), so the duration, not the odometry, ends it."""
        cfg = self.config.follower
        rate = min(cfg.max_wz, 1.3 * self.predictor.profile.command.dead_band_yaw)
        periods = max(1, round(abs(angle) / (rate * cfg.dt)))
        twist = Twist(0.0, 0.0, math.copysign(rate, angle))
        for _ in range(periods):
            if not self._apply(twist):
                return

    def _turn_tolerance(self, angle: float) -> float:
        """How far off a settled turn may end before it is corrected (rad): half the accepted
        max(2 deg, 5 %)."""
        return 0.5 * max(math.radians(2.0), 0.05 * abs(angle))

    def _turn_once(self, target: float) -> None:
        """Turn toward odometry yaw ``target``, stopping in time for the predicted coast."""
        cfg = self.config.follower
        for _ in range(self.config.max_steps_per_call):
            yaw = float(self.plant.odometry()[2])
            twist = turn_twist(yaw, target, cfg)
            if twist is None:
                return
            if self.predictor is not None:
                err = wrap_angle(target - yaw)
                sign = 1.0 if err >= 0 else -1.0

                def rest(scale: float, twist=twist, sign=sign) -> float:
                    t = Twist(0.0, 0.0, twist.wz * scale) if scale > 0 else None
                    return sign * float(self.predictor.rest_after(t, cfg.dt)[2])

                if rest(1.0) > abs(err):
                    if rest(0.0) >= abs(err) - 0.2 * cfg.turn_tolerance:
                        return
                    twist = self._scaled(
                        twist, rest, abs(err), lambda t, k: Twist(0.0, 0.0, t.wz * k)
                    )
            if not self._apply(twist):
                return

    def _settle(self) -> None:
        """Send zero twists until the odometry says the robot stands (or ``max_wait_s``)."""
        rule = self.config.settle
        dt = self.config.follower.dt
        if self._waited_until == self.plant.time:
            return  # a wait just ended and nothing happened since: no second wait
        waited = 0.0
        while not self.fell and not rule.settled(self.odometry[-200:]):
            if waited >= rule.max_wait_s - 1e-9:
                break
            self._apply(Twist())
            waited += dt
        self._waited_until = self.plant.time

    def _elapse(self, seconds: float) -> None:
        """Let ``seconds`` pass while a call is pending: in sync mode nothing is sent (the last
        command lapses); in async mode the robot follows the current plan, standing at its end."""
        dt = self.config.follower.dt
        left = float(seconds)
        while left > 1e-9 and not self.fell:
            h = min(dt, left)
            self._pending_step(h)
            left -= h

    def _pending_step(self, h: float) -> None:
        """One control period of ``h`` s while a call is pending."""
        if self.asynchronous:
            twist = self.follower.step(self.plant.odometry())
            if twist is None:
                twist = Twist()
            if not self._apply(twist, h):
                self.follower.set_waypoints(np.zeros((0, 2)))  # blocked: drop the plan
            return
        checkpoint()  # a safe point in the coast while a call is pending
        t0 = time.perf_counter()
        step = self._coast(h)
        if self.predictor is not None:
            self.predictor.waited(h)
        self.clock.add("control", time.perf_counter() - t0)
        self._after_step(step)

    def _apply(self, twist: Twist, dt: float | None = None) -> bool:
        """One control period; False when the plant refused the whole move (blocked) or the
        robot fell."""
        checkpoint()  # a safe point between control periods (and the renders between them)
        t0 = time.perf_counter()
        before = self.plant.odometry()
        self.twists.append((self.plant.time, twist.vx, twist.vy, twist.wz))
        dt = self.config.follower.dt if dt is None else dt
        step = self.plant.apply(twist, dt)
        if self.predictor is not None:
            self.predictor.sent(twist, dt)
        self.clock.add("control", time.perf_counter() - t0)
        if not self._after_step(step):
            return False
        if self.stall.observe(float(self.plant.time), twist, step.pose2d):
            self.plant.stop()  # commanded, not moving: stop it and end the call
            return False
        moved = np.linalg.norm(step.pose2d[:2] - before[:2]) > 1e-6 or abs(twist.wz) > 0
        return not (step.collided and not moved)

    def _after_step(self, step: PlantStep) -> bool:
        """Log a control period's outcome; False when the robot fell."""
        self._log_pose()
        self._step_count += 1
        if step.collided:
            self.collision_times.append(float(self.plant.time))
        if step.fell:
            self.falls += 1
            self.fell = True
            self.fall_times.append(float(self.plant.time))
            return False
        if self._step_count % max(1, self.config.video_every) == 0:
            t0 = time.perf_counter()
            if self.recorder is not None and self.recorder.video:
                fwd = self.frames.frame(self.config.forward_camera, depth=False)
                self._video(fwd.rgb)
            self.clock.add("rendering", time.perf_counter() - t0)
        return True

    def _last_odometry(self) -> np.ndarray:
        """The odometry now, or the last logged one when the robot link has failed."""
        try:
            return self.plant.odometry()
        except PlantError:
            return np.asarray(self.odometry[-1][1:], dtype=np.float64)

    def _log_pose(self) -> None:
        t = float(self.plant.time)
        x, y, yaw = self._true_pose()
        self.poses.append((t, float(x), float(y), float(yaw)))
        ox, oy, oyaw = self.plant.odometry()
        self.odometry.append((t, float(ox), float(oy), float(oyaw)))

    def _video(self, forward_rgb: np.ndarray) -> None:
        if self.recorder is not None and self.recorder.video:
            self.recorder.add_video_frame(
                forward_rgb, self._last_down, time_s=float(self.plant.time), calls=self.calls
            )

    def _stuck(self) -> bool:
        n = self.config.stuck_calls
        if len(self.calls) < n:
            return False
        recent = [c.pose_before[:2] for c in self.calls[-n:]] + [self.calls[-1].pose_after[:2]]
        pts = np.asarray(recent)
        return float(np.max(np.linalg.norm(pts - pts[0], axis=1))) < self.config.stuck_distance

    def _report(self, record: CallRecord) -> None:
        if self.progress is None:
            return
        x, y, yaw = record.pose_after or record.pose_before
        dist = ""
        if self.goal is not None and self.scene is not None:
            d = self.scene.walkable.geodesic_distance(np.array([x, y]), self.goal[:2])
            dist = f" d_goal={d:.2f}m"
        text = (record.stage1_text or "").strip()
        if record.stage2_text:
            text += " " + record.stage2_text.strip()
        if len(text) > 60:
            text = text[:57] + "..."
        err = f" error={record.error}" if record.error else ""
        self.progress(
            f"call {record.index:3d} pose=({x:6.2f},{y:6.2f},{math.degrees(yaw):6.1f}deg){dist}"
            f" answer={text!r} -> {record.executed}{err}"
        )
