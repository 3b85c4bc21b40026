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
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from traj_vln_mj.control.base import Plant, SimulatedPlant
from traj_vln_mj.control.follower import FollowerConfig, Twist, WaypointFollower, turn_twist
from traj_vln_mj.control.stall import StallConfig, StallDetector
from traj_vln_mj.errors import EpisodeError, PlanParseError, PlantError, UnreachableGoalError
from traj_vln_mj.geometry import (
    denormalize_pixels,
    deproject_pixels,
    resample_path,
    transform_points,
    world_T_base_from_pose2d,
)
from traj_vln_mj.grammar import LookDown, Stop, Turn, parse_stage1, parse_trajectory
from traj_vln_mj.grounding import ground_instruction, grounding_record, object_goal
from traj_vln_mj.metrics import EpisodeMetrics, MetricsConfig, compute_metrics
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planners.base import (
    ExecutionMode,
    Planner,
    Privileged,
    Stage1Request,
    Stage2Request,
)
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import believed_intrinsics
from traj_vln_mj.sensors import Frame, FrameSource

if TYPE_CHECKING:  # pinocchio is imported where the camera model is built
    from traj_vln_mj.robot.extrinsics import PinocchioCameras

#: Accepted ``execution`` values (kept for callers that list them).
EXECUTION_MODES = tuple(m.value for m in ExecutionMode)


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

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "execution", ExecutionMode(self.execution))
        except ValueError:
            raise EpisodeError(
                f"execution {self.execution!r} is not one of {', '.join(EXECUTION_MODES)}"
            ) from None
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
    Ctrl-C ends the episode as ``interrupted`` with its partial record kept.
    """
    from traj_vln_mj.world import World, build_world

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
        self._true_pose = self.plant.true_pose2d if simulated else self.plant.odometry
        self._last_down: tuple[np.ndarray, np.ndarray] | None = None
        self._step_count = 0
        self.stall = StallDetector(StallConfig.from_profile())  # control/stall.py (issue 25)
        self.reference: np.ndarray | None = None
        self.episode_reference: np.ndarray | None = None

    # -- top level --------------------------------------------------------------------------------

    def run(self, start_pose: np.ndarray, episode) -> EpisodeResult:
        wall0 = time.perf_counter()
        plant = self.plant
        plant.reset(start_pose)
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
                outcome = self._call_guarded(record)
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
        except KeyboardInterrupt:
            termination = Termination.INTERRUPTED
            if record is not None:
                record.error = "interrupted (Ctrl-C)"
                record.error_type = "KeyboardInterrupt"
                self._close_record(record)
        wall = time.perf_counter() - wall0
        self.clock.add("total", wall)
        return self._result(termination, episode, wall)

    def _call_guarded(self, record: CallRecord) -> Termination | None:
        """One call; the termination it causes, or None to go on."""
        try:
            outcome = self._call(record)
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
        )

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

        Anything the planner raises becomes :class:`_PlannerRaisedError` (the episode then ends as
        ``planner_error``, with the exception's type and message recorded).
        """
        last_error = ""
        for attempt in range(1, self.config.max_parse_retries + 2):
            t0 = time.perf_counter()
            try:
                text = ask()
            except Exception as exc:  # the planner boundary
                raise _PlannerRaisedError(exc) from exc
            finally:
                elapsed = time.perf_counter() - t0
                self.clock.add("planning", elapsed)
                record.wall_s[stage] = record.wall_s.get(stage, 0.0) + elapsed
            record.attempts = attempt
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

    def _call(self, record: CallRecord) -> str:
        cfg = self.config
        images = self.planner.images
        t0 = time.perf_counter()
        forward = self.frames.frame(cfg.forward_camera, depth=False)
        self.clock.add("rendering", time.perf_counter() - t0)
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
        if action is None:
            return "parse_failure"
        record.stage1_parsed = (
            type(action).__name__ if not isinstance(action, Turn) else (f"Turn({action.steps})")
        )
        if isinstance(action, Stop):
            record.executed = "stop"
            return "stop"
        if isinstance(action, Turn):
            self._turn(action.angle_rad)
            record.executed = f"turn {math.degrees(action.angle_rad):+.0f} deg"
            return "turn"
        if not isinstance(action, LookDown):  # pragma: no cover - grammar returns only these
            raise EpisodeError(f"unexpected stage-1 action {action!r}")
        t0 = time.perf_counter()
        down = self.frames.frame(cfg.down_camera, depth=True)
        self.clock.add("rendering", time.perf_counter() - t0)
        record.down_frame = down
        # the robot's own extrinsic (believed mount, joint states, pelvis attitude), once a call
        base_T_cam = self.io.cameras.base_T_cam(cfg.down_camera, self.plant.body_state())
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
        if uv_norm is None:
            return "parse_failure"
        return self._execute_trajectory(record, uv_norm, down, base_T_cam)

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
        # waypoints go into the robot's odometry frame (what it believes the world is)
        world_T_base = world_T_base_from_pose2d(*self.plant.odometry())
        pts_world = transform_points(world_T_base, pts_base) if len(pts_base) else pts_base
        record.waypoints_base = pts_base.tolist()
        record.waypoints_world = pts_world.tolist()
        self._last_down = (down.rgb, uv[ok])
        if len(pts_world) == 0:
            record.executed = "nothing (no valid depth under the trajectory)"
            return "empty"
        if self.mode is ExecutionMode.PIXEL_GOAL:
            targets = self._pixel_goal_moves(pts_world[-1, :2])
            if targets is None:
                record.executed = "nothing executed: unreachable"
                return "empty"
            record.executed = f"pixel-goal: {len(targets)} moves"
        else:
            targets = pts_world[: cfg.waypoints_per_call, :2]
            if self.scene is not None and not all(
                self.scene.walkable.reachable(self.plant.odometry()[:2], t) for t in targets
            ):
                record.executed = "nothing executed: unreachable"
                return "empty"
            record.executed = f"trajectory: {len(targets)} of {len(pts_world)} waypoints"
        before = self.plant.collisions
        stalls = self.stall.stalls
        self._follow(targets)
        record.collisions = self.plant.collisions - before
        if self.stall.stalls > stalls:
            record.executed += "; stalled: the robot did not move (stopped)"
        return "moved"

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
        self.follower.set_waypoints(targets)
        self.stall.reset_call()
        for _ in range(self.config.max_steps_per_call):
            twist = self.follower.step(self.plant.odometry())
            if twist is None:
                return
            if not self._apply(twist):
                return

    def _turn(self, angle: float) -> None:
        target = self.plant.odometry()[2] + angle
        for _ in range(self.config.max_steps_per_call):
            twist = turn_twist(self.plant.odometry()[2], target, self.config.follower)
            if twist is None:
                return
            if not self._apply(twist):
                return

    def _apply(self, twist: Twist) -> bool:
        """One control period; False when the plant refused the whole move (blocked) or the
        robot fell."""
        t0 = time.perf_counter()
        before = self.plant.odometry()
        self.twists.append((self.plant.time, twist.vx, twist.vy, twist.wz))
        step = self.plant.apply(twist, self.config.follower.dt)
        self.clock.add("control", time.perf_counter() - t0)
        self._log_pose()
        self._step_count += 1
        if step.collided:
            self.collision_times.append(float(self.plant.time))
        if step.fell:
            self.falls += 1
            self.fell = True
            self.fall_times.append(float(self.plant.time))
            return False
        if self.stall.observe(float(self.plant.time), twist, step.pose2d):
            self.plant.stop()  # commanded, not moving: stop it and end the call
            return False
        if self._step_count % max(1, self.config.video_every) == 0:
            t0 = time.perf_counter()
            if self.recorder is not None and self.recorder.video:
                fwd = self.frames.frame(self.config.forward_camera, depth=False)
                self._video(fwd.rgb)
            self.clock.add("rendering", time.perf_counter() - t0)
        moved = np.linalg.norm(step.pose2d[:2] - before[:2]) > 1e-6 or abs(twist.wz) > 0
        return not (step.collided and not moved)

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
