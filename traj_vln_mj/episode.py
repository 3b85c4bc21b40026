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
import numbers
import time
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import numpy as np

from traj_vln_mj.control.base import Plant, PlantKind, SimulatedPlant
from traj_vln_mj.control.controller import Controller, Plan, TurnRequest
from traj_vln_mj.control.follower import FollowerConfig
from traj_vln_mj.control.follower_controller import FollowerController
from traj_vln_mj.control.registry import ControllerSpec, describe, make_controller
from traj_vln_mj.control.response import load_response_profile
from traj_vln_mj.control.settle import SettleRule
from traj_vln_mj.conversation import (
    CallOutcome,
    CallRecord,
    Conversation,
    ConversationIO,
    PlannerRaisedError,
    Waypoints,
    record_error,
    resize_rgb,
    uniform_history,
)
from traj_vln_mj.episode_io import EpisodeIO
from traj_vln_mj.episode_log import (
    EpisodeLog,
    VideoLog,
    episode_metrics,
    stop_overshoot,
    turn_record,
    waypoint_error,
)
from traj_vln_mj.errors import ConfigError, EpisodeError, PlantError, UnreachableGoalError
from traj_vln_mj.execution import Execution, stand_plan
from traj_vln_mj.geometry import (
    invert_transform,
    resample_path,
    transform_points,
    world_T_base_from_pose2d,
    wrap_angle,
)
from traj_vln_mj.grammar import Turn
from traj_vln_mj.grounding import ground_instruction, grounding_record, object_goal
from traj_vln_mj.interrupts import SignalInterrupt, checkpoint
from traj_vln_mj.metrics import EpisodeMetrics, MetricsConfig
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planner_latency import PlannerLatency, parse_planner_latency
from traj_vln_mj.planners.base import ExecutionMode, Planner, Privileged
from traj_vln_mj.planners.members import complete_planner
from traj_vln_mj.recorder import RunRecorder
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.sensors import Frame
from traj_vln_mj.world import World, build_world

if TYPE_CHECKING:
    from traj_vln_mj.recorder import RunRecorder
    from traj_vln_mj.scene import Episode, Scene

T = TypeVar("T")

__all__ = [
    "EXECUTION_MODES",
    "CallOutcome",
    "CallRecord",
    "EpisodeConfig",
    "EpisodeIO",
    "EpisodeResult",
    "GoalSpec",
    "PlanningMode",
    "check_reachable",
    "controller_for",
    "reference_through",
    "resize_rgb",
    "resolve_goal",
    "run_episode",
    "uniform_history",
]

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
    #: The control logic (``--controller``): the default, the shipped follower, is set up from
    #: ``follower``, ``max_corrections``, ``max_steps_per_call``, ``coast_prediction`` and
    #: ``believed_response`` above (:func:`controller_for`).
    controller: ControllerSpec = field(default_factory=ControllerSpec)

    def __post_init__(self) -> None:
        for name in ("max_calls", "waypoints_per_call", "max_moves_per_call"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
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
    #: The controller that ran, with every setting (:func:`control.registry.describe`).
    controller: dict[str, Any] = field(default_factory=dict)


#: Timestamps above this (s) are system-clock epoch times (2001 on), not an episode's clock.
_EPOCH_2001 = 978307200.0


def reference_through(
    walkable: Any, start_xy: np.ndarray, waypoints: list[np.ndarray]
) -> np.ndarray:
    """Geodesic reference path (N, 2) from ``start_xy`` through ``waypoints`` in order
    (``walkable``: the scene's :class:`~traj_vln_mj.scene.WalkableGrid`)."""
    pieces: list[np.ndarray] = []
    start = np.asarray(start_xy, dtype=np.float64)[:2]
    for goal in waypoints:
        piece = np.asarray(walkable.shortest_path(start, np.asarray(goal)[:2]), dtype=np.float64)
        pieces.append(piece if not pieces else piece[1:])
        start = piece[-1]
    return np.concatenate(pieces) if pieces else start[None]


def check_reachable(
    walkable: Any, start_xy: np.ndarray, goal_xy: np.ndarray, what: str = "goal"
) -> None:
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

    goal: np.ndarray | None
    subgoals: list[np.ndarray]
    instruction: str
    grounded: list[dict[str, Any]]


def resolve_goal(
    scene: Any,
    *,
    episode: Episode | None = None,
    instruction: str | None = None,
    goal_xy: Any = None,
    start_xy: Any = None,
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
        subgoals: list[np.ndarray] = [goal]
        grounded: list[dict[str, Any]] = []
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
    target: EpisodeIO | World | Scene,
    planner: Planner,
    config: EpisodeConfig | None = None,
    *,
    episode: Episode | None = None,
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

    ``target``: an :class:`EpisodeIO`: ``world.episode_io(believed_mounts)`` in simulation, or
    a plant and frame source without a scene (the real robot, the twin). Deprecated for one
    release (a ``DeprecationWarning``): a :class:`~traj_vln_mj.world.World` (its
    ``episode_io(believed_mounts)`` is used) or a scene (a world is built for it, closed after);
    ``believed_mounts`` only applies to these. ``planner`` needs ``stage1``, ``stage2``,
    ``images`` and ``coord_scale``; ``execution``, ``reset``, ``close`` and ``name`` are optional
    (:mod:`traj_vln_mj.planners.members`). Ctrl-C ends the episode as ``interrupted`` with its
    partial record kept.
    """
    planner = complete_planner(planner)  # a planner missing a required member: refused here
    config = config or EpisodeConfig()
    with _episode_io(target, config, believed_mounts) as io:
        if io.reseed is not None:
            io.reseed(config.seed)  # a reused world gives the same episode
        where = _episode_start(io, episode, instruction, start, goal, progress)
        recorder = None
        if out_dir is not None:
            recorder = RunRecorder(Path(out_dir), video=video)
        loop = _Loop(io, planner, config, where.spec, recorder, on_call, progress)
        result = _run_recorded(loop, where, episode, recorder)
        if recorder is not None:
            result.out_dir = recorder.finish(
                result,
                scene=io.scene,
                episode=episode,
                config=config,
                run_config=run_config or {},
                planner=planner,
            )
        return result


@contextmanager
def _episode_io(
    target: EpisodeIO | World | Scene, config: EpisodeConfig, believed_mounts: dict | None
) -> Iterator[EpisodeIO]:
    """``target`` as an :class:`EpisodeIO`; the deprecated World and Scene forms warn (a world
    built here for a scene is closed after)."""
    if isinstance(target, EpisodeIO):
        yield target
        return
    what = "a World" if isinstance(target, World) else "a scene"
    warnings.warn(
        f"run_episode({what}) is deprecated; pass world.episode_io(believed_mounts) "
        "(build_world(scene) first for a scene)",
        DeprecationWarning,
        stacklevel=4,
    )
    if isinstance(target, World):
        yield target.episode_io(believed_mounts)
        return
    world = build_world(target, seed=config.seed)
    try:
        yield world.episode_io(believed_mounts)
    finally:
        world.close()


class EpisodeStart(NamedTuple):
    """Where an episode starts (``pose`` (x, y, yaw), odometry = world at the start) and goes."""

    pose: np.ndarray
    spec: GoalSpec


def _episode_start(
    io: EpisodeIO,
    episode: Episode | None,
    instruction: str | None,
    start: tuple[float, float, float] | None,
    goal: tuple[float, float] | None,
    progress: Callable[[str], None] | None,
) -> EpisodeStart:
    """The start pose and the goal (in a scene), or just the instruction (on a robot)."""
    scene = io.scene
    if scene is None:
        text = (instruction or "").strip()
        if not text:
            raise EpisodeError("the instruction is empty; give one, e.g. 'walk to the sofa'")
        return EpisodeStart(np.zeros(3), GoalSpec(None, [], text, []))
    start_pose = _resolve_start(scene, episode, start)
    spec = resolve_goal(
        scene, episode=episode, instruction=instruction, goal_xy=goal, start_xy=start_pose
    )
    if spec.grounded and progress is not None:
        progress("grounded: " + "; ".join(g["description"] for g in spec.grounded))
    return EpisodeStart(start_pose, spec)


def _run_recorded(
    loop: _Loop, where: EpisodeStart, episode: Episode | None, recorder: RunRecorder | None
) -> EpisodeResult:
    """Run the loop; a half-written run folder is removed when it raises."""
    try:
        result = loop.run(where.pose, episode)
        result.grounded = where.spec.grounded
        return result
    except BaseException:
        if recorder is not None:
            recorder.abort()
        raise


def controller_for(config: EpisodeConfig, plant: Plant) -> Controller:
    """The controller the loop drives on ``plant``: the one ``config.controller`` names (built by
    :func:`~traj_vln_mj.control.registry.make_controller`); the default, the shipped follower,
    takes this config's ``follower``, ``max_corrections``, ``max_steps_per_call``,
    ``coast_prediction`` and ``believed_response`` (no believed profile on the kinematic plant,
    which has neither latency nor coast)."""
    kinematic = plant.kind is PlantKind.KINEMATIC
    if config.controller != ControllerSpec():
        return make_controller(config.controller, kinematic=kinematic)
    follower = {f.name: getattr(config.follower, f.name) for f in fields(FollowerConfig)}
    settings = FollowerController.Config(
        **follower,
        max_corrections=config.max_corrections,
        coast_prediction=config.coast_prediction,
        max_steps=config.max_steps_per_call,
    )
    use_profile = config.coast_prediction and not kinematic
    profile = load_response_profile(config.believed_response) if use_profile else None
    return FollowerController(settings, profile=profile)


def _resolve_start(
    scene: Any, episode: Episode | None, start: tuple[float, float, float] | None
) -> np.ndarray:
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


class _Truth(NamedTuple):
    """The simulator's truth a privileged planner may read (world frame)."""

    goal: np.ndarray | None
    subgoals: tuple[np.ndarray, ...]
    scene: Any
    reference_path: np.ndarray | None


class _LoopIO(ConversationIO):
    """The live loop's side of the conversation: frames captured from the frame source with the
    capture-time robot state, simulated latency paid by stepping the plant, truth for
    privileged planners."""

    def __init__(
        self,
        io: EpisodeIO,
        config: EpisodeConfig,
        execution: Execution,
        true_pose: Callable[[], np.ndarray],
        simulated: bool,
    ) -> None:
        self.plant = io.plant
        self.frames = io.frames
        self.config = config
        self.execution = execution
        self.log = execution.log
        self.true_pose = true_pose
        self.simulated = simulated
        self.truth = _Truth(None, (), io.scene, None)

    def capture(self, camera: str, *, depth: bool) -> Frame:
        """A frame of ``camera`` now, carrying the capture time, body state and odometry pose."""
        t0 = time.perf_counter()
        frame = self.frames.frame(camera, depth=depth)
        if frame.body_state is None or frame.odometry_pose2d is None:
            frame = self._with_capture_state(frame)
        self.log.clock.add("rendering", time.perf_counter() - t0)
        return frame

    def _with_capture_state(self, frame: Frame) -> Frame:
        """``frame`` with the robot's body state and odometry pose at its capture, on the
        plant's clock. A base with a state history (``state_at``: the SDK base) interpolates
        it at the frame's timestamp where that is a system-clock (epoch) time, as RealSense
        frames in the global time domain are (``time_of_epoch`` maps it); otherwise the
        state now."""
        plant = self.plant
        now = float(plant.time)
        state_at = getattr(plant, "state_at", None)
        if state_at is None:
            return replace(
                frame, body_state=plant.body_state(), odometry_pose2d=plant.odometry(), time=now
            )
        t = now
        if frame.time > _EPOCH_2001 and hasattr(plant, "time_of_epoch"):
            t = min(now, float(plant.time_of_epoch(frame.time)))
        body, pose = state_at(t)
        return replace(frame, body_state=body, odometry_pose2d=pose, time=t)

    def privileged(self, down: Frame | None, base_T_cam: np.ndarray | None) -> Privileged:
        truth = self.truth
        return Privileged(
            base_pose2d=self.true_pose(),
            goal=truth.goal,
            down_frame=down,
            base_T_cam=base_T_cam,
            scene=truth.scene,
            subgoals=truth.subgoals,
            reference_path=truth.reference_path,
        )

    def answer(self, ask: Callable[[], T]) -> T:
        """The planner's answer. On a robot in async mode the call runs beside the control
        loop, which keeps following the current plan until the answer is there."""
        if self.simulated or not self.execution.asynchronous:
            return ask()
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner-call")
        try:
            future = pool.submit(ask)
            while not future.done() and not self.log.fell:
                self.execution.pending_step(self.execution.dt)
            return future.result()
        finally:
            pool.shutdown(wait=False)

    def pay_latency(self, call: int, stage: int, attempt: int, wall_s: float) -> float:
        """Let the attempt's latency pass in simulated time; on a robot the call took its wall
        time, which has passed already."""
        if not self.simulated:
            return float(wall_s)
        cfg = self.config
        seconds = cfg.latency.seconds_for(
            seed=cfg.seed, call=call, stage=stage, attempt=attempt, wall_s=wall_s
        )
        self.execution.elapse(seconds)
        return float(seconds)

    def now(self) -> float:
        return float(self.plant.time)

    def stopped(self) -> bool:
        return self.log.fell

    def seen(self, forward: Frame) -> None:
        self.log.video.add(forward.rgb, float(self.plant.time))

    def spent(self, key: str, seconds: float) -> None:
        self.log.clock.add(key, seconds)


class _Loop:
    """The stateful loop of one episode (see :func:`run_episode`): the conversation asks,
    the execution drives the controller, the log records."""

    def __init__(
        self,
        io: EpisodeIO,
        planner: Planner,
        config: EpisodeConfig,
        spec: GoalSpec,
        recorder: RunRecorder | None,
        on_call: Callable[[CallRecord], None] | None,
        progress: Callable[[str], None] | None,
    ) -> None:
        self.plant = io.plant
        self.scene: Any = io.scene  # walkable grid calls take arrays (typed Sequence[float])
        self.planner = planner
        self.config = config
        self.spec = spec
        self.goal = spec.goal
        self.on_call = on_call
        self.progress = progress
        self.calls: list[CallRecord] = []
        self.signal: str | None = None
        # the truth where the plant knows it (simulation), else its odometry; decided once (a
        # runtime protocol check per control period is not free)
        self.simulated = isinstance(self.plant, SimulatedPlant)
        if not self.simulated and not config.latency.is_zero:
            raise EpisodeError(
                f"planner latency {config.planner_latency} is simulated time; on a robot the "
                "planner's own time passes (use --planner-latency 0)"
            )
        self.mode = self._execution_mode(planner)
        plant = self.plant
        self.true_pose = plant.true_pose2d if isinstance(plant, SimulatedPlant) else plant.odometry
        video = VideoLog(
            recorder,
            io.frames,
            forward_camera=config.forward_camera,
            every=config.video_every,
            calls=self.calls,
        )
        self.log = EpisodeLog(self.plant, self.true_pose, video)
        self.controller = controller_for(config, self.plant)
        self.execution = Execution(
            self.plant,
            self.controller,
            self.log,
            settle=config.settle,
            max_steps=config.max_steps_per_call,
            asynchronous=config.planning is PlanningMode.ASYNC,
        )
        self.asynchronous = self.execution.asynchronous
        self.io = _LoopIO(io, config, self.execution, self.true_pose, self.simulated)
        self.conversation = self._conversation(io)
        self.reference: np.ndarray | None = None

    def _conversation(self, io: EpisodeIO) -> Conversation:
        """The episode's conversation: frames and latency through the loop, the robot's
        (believed) camera model and intrinsics."""
        config = self.config
        return Conversation(
            self.planner,
            self.io,
            instruction=self.spec.instruction,
            cameras=io.cameras,
            intrinsics_mounts=io.mounts if io.believed else None,
            forward_camera=config.forward_camera,
            down_camera=config.down_camera,
            max_parse_retries=config.max_parse_retries,
        )

    def _execution_mode(self, planner: Planner) -> ExecutionMode:
        mode = self.config.execution
        if mode is ExecutionMode.AUTO:
            mode = ExecutionMode(planner.execution)
        if mode is ExecutionMode.PIXEL_GOAL and self.scene is None:
            raise EpisodeError(
                "pixel-goal execution walks the simulated scene's shortest path; it needs a "
                "scene (use execution 'trajectory' on a robot)"
            )
        return mode

    # -- top level --------------------------------------------------------------------------------

    def run(self, start_pose: np.ndarray, episode: Episode | None) -> EpisodeResult:
        wall0 = time.perf_counter()
        self.plant.reset(start_pose)
        self.controller.reset()
        self.io.truth = self._truth(episode)
        self.log.log_pose()
        termination = self._run_calls()
        wall = time.perf_counter() - wall0
        self.log.clock.add("total", wall)
        result = self._result(termination, episode, wall)
        result.signal = self.signal
        return result

    def _truth(self, episode: Episode | None) -> _Truth:
        spec = self.spec
        reference = None
        if episode is not None and self.goal is not None and self._episode_goal(episode):
            reference = np.asarray(episode.reference_path, dtype=np.float64)
        subgoals = tuple(np.asarray(g, dtype=np.float64) for g in spec.subgoals)
        return _Truth(self.goal, subgoals, self.scene, reference)

    def _run_calls(self) -> Termination:
        """Planner calls until one ends the episode; how it ended."""
        plant = self.plant
        record: CallRecord | None = None
        try:
            try:
                self.planner.reset(self.spec.instruction)
            except Exception as exc:  # the planner boundary: nothing it raises crashes the loop
                raise PlannerRaisedError(exc) from exc
            for index in range(self.config.max_calls):
                record = CallRecord(index=index, pose_before=plant.odometry().tolist())
                started = float(plant.time)
                outcome = self._call_guarded(record)
                if outcome is None and self.asynchronous and float(plant.time) <= started:
                    self.execution.pending_step(self.execution.dt)  # a call spans >= one period
                self._close_record(record)
                record = None
                if outcome is not None:
                    return outcome
                if self._stuck():
                    return Termination.STUCK
        except PlannerRaisedError as exc:  # raised by reset()
            record = CallRecord(index=len(self.calls), pose_before=plant.odometry().tolist())
            record_error(record, exc.original)
            self._close_record(record)
            return Termination.PLANNER_ERROR
        except KeyboardInterrupt as exc:
            self.signal = exc.name if isinstance(exc, SignalInterrupt) else "SIGINT"
            if record is not None:
                record.error = f"interrupted ({self.signal})"
                record.error_type = "KeyboardInterrupt"
                self._close_record(record)
            return Termination.INTERRUPTED
        return Termination.MAX_CALLS

    def _call_guarded(self, record: CallRecord) -> Termination | None:
        """One call; the termination it causes, or None to go on."""
        collisions = self.plant.collisions
        try:
            outcome = self._call(record)
            record.collisions = self.plant.collisions - collisions
        except PlannerRaisedError as exc:
            record_error(record, exc.original)
            return Termination.PLANNER_ERROR
        except PlantError as exc:  # the robot link failed: stop here, keep the record
            record_error(record, exc)
            return Termination.ROBOT_ERROR
        if self.log.fell:
            return Termination.FELL
        if self.execution.stall.exhausted:
            return Termination.STALLED
        return _ENDS.get(outcome)

    def _close_record(self, record: CallRecord) -> None:
        record.pose_after = self.log.last_odometry().tolist()
        self.calls.append(record)
        if self.on_call is not None:
            self.on_call(record)
        self._report(record)

    def _result(
        self, termination: Termination, episode: Episode | None, wall: float
    ) -> EpisodeResult:
        log = self.log
        arrays = log.arrays()
        metrics = None
        if self.goal is not None and self.scene is not None:
            metrics = self._metrics(arrays.poses, termination, episode, wall)
        return EpisodeResult(
            termination=termination,
            calls=self.calls,
            poses=arrays.poses,
            metrics=metrics,
            goal=self.goal,
            subgoals=[list(map(float, g)) for g in self.spec.subgoals],
            instruction=self.spec.instruction,
            timing=dict(log.clock.totals),
            reference_path=self.reference,
            odometry=arrays.odometry,
            twists=arrays.twists,
            falls=log.falls,
            collision_times=log.collision_times,
            fall_times=log.fall_times,
            contact_times=list(getattr(self.plant, "contact_times", ())),
            controller=describe(self.controller, self.config.controller),
        )

    def _metrics(
        self, poses: np.ndarray, termination: Termination, episode: Episode | None, wall: float
    ) -> EpisodeMetrics:
        assert self.goal is not None and self.scene is not None  # internal: checked by _result
        walkable = self.scene.walkable
        reference = episode.reference_path if episode is not None else None
        if reference is None:
            reference = reference_through(walkable, poses[0, 1:3], self.spec.subgoals)
        self.reference = np.asarray(reference, dtype=np.float64)
        counts = {
            "called_stop": termination == Termination.STOP,
            "collisions": self.plant.collisions,
            "falls": self.log.falls,
            "parse_failures": self.conversation.parse_failures,
            "wall_time_s": wall,
            "sim_time_s": float(self.plant.time),
        }
        return episode_metrics(
            poses,
            goal=self.goal,
            geodesic=walkable.geodesic_distance,
            reference=self.reference,
            measure=self.config.metrics,
            calls=self.calls,
            counts=counts,
        )

    def _episode_goal(self, episode: Episode) -> bool:
        """True when the goal in use is the episode's own (its reference path then applies)."""
        assert self.goal is not None  # internal: checked by the caller
        return bool(np.allclose(np.asarray(episode.goals[0])[:2], self.goal[:2]))

    # -- one planner call -------------------------------------------------------------------------

    def _call(self, record: CallRecord) -> CallOutcome:
        checkpoint()
        if not self.asynchronous:
            self.execution.settle()  # the paper's loop: stop, wait until settled, then look
            if self.log.fell:
                return CallOutcome.FELL
        answer = self.conversation.call(record)
        if answer.outcome is CallOutcome.STOP:
            record.executed = "stop"
            self.controller.set_plan(stand_plan(self.plant.odometry()))  # a late STOP ends here
            self.execution.settle()
            return CallOutcome.STOP
        if answer.outcome is CallOutcome.TURN:
            assert isinstance(answer.action, Turn) and answer.forward is not None  # the grammar's
            record.executed = f"turn {math.degrees(answer.action.angle_rad):+.0f} deg"
            from_yaw = float(np.asarray(answer.forward.odometry_pose2d)[2])
            self._turn(record, answer.action.angle_rad, from_yaw)
            return CallOutcome.TURN
        if answer.outcome is CallOutcome.TRAJECTORY and answer.waypoints is not None:
            return self._execute_trajectory(record, answer.waypoints)
        return answer.outcome

    def _turn(self, record: CallRecord, angle: float, from_yaw: float) -> None:
        """Turn by ``angle`` from the capture-time odometry yaw ``from_yaw``; settle; record the
        settled true yaw change and the peak excursion past the target."""
        plant = self.plant
        record.execution_start_s = float(plant.time)
        true0 = float(self.true_pose()[2])
        true_target = true0 + angle + wrap_angle(from_yaw - float(plant.odometry()[2]))
        first = len(self.log.poses)
        self.execution.stall.reset_call()
        self.controller.request_turn(TurnRequest(angle_rad=angle, from_yaw_rad=from_yaw))
        self._run_watched(record)
        record.execution_end_s = float(plant.time)
        if self.simulated:
            record.turn = turn_record(self.log.poses, first, true0, true_target, angle)

    def _run_watched(self, record: CallRecord) -> None:
        """Run the controller's request; a stall during it (a turn's or a plan's) is noted in
        ``record.executed``, which the fault suite and a reader of ``episode.json`` count."""
        stall = self.execution.stall
        stalls = stall.stalls
        self.execution.run_request()
        if stall.stalls > stalls:
            record.executed = f"{record.executed}; stalled: the robot did not move (stopped)"

    def _execute_trajectory(self, record: CallRecord, wp: Waypoints) -> CallOutcome:
        self.log.video.last_down = (wp.down.rgb, wp.uv)
        pts_world = wp.odom if wp.odom is not None else np.zeros((0, 3))
        if len(pts_world) == 0:
            record.executed = "nothing (no valid depth under the trajectory)"
            return CallOutcome.EMPTY
        chosen = self._targets(record, wp, pts_world)
        if chosen is None:
            record.executed = "nothing executed: unreachable"
            return CallOutcome.EMPTY
        plant = self.plant
        record.execution_start_s = float(plant.time)
        if self.simulated:
            record.waypoint_error_m = waypoint_error(
                wp.down, chosen.uv, chosen.measured_xy, self.true_pose(), plant.odometry()
            )
        plan = self._plan(wp, chosen.targets)
        if self.asynchronous:  # follow it while the next call is made
            self.controller.set_plan(plan)
            return CallOutcome.MOVED
        start_true, start_odometry = self.true_pose(), plant.odometry()
        self.execution.stall.reset_call()
        self.controller.set_plan(plan)
        self._run_watched(record)
        self.execution.settle()
        record.execution_end_s = float(plant.time)
        if self.simulated:
            record.stop_overshoot_m = stop_overshoot(
                self.true_pose(), start_true, start_odometry, chosen.targets
            )
        return CallOutcome.MOVED

    def _targets(self, record: CallRecord, wp: Waypoints, pts_world: np.ndarray) -> _Targets | None:
        """The waypoints to follow (odometry frame) and the pixels they measure; None when
        unreachable. ``record.executed`` says what runs."""
        if self.mode is ExecutionMode.PIXEL_GOAL:
            moves = self._pixel_goal_moves(pts_world[-1, :2])
            if moves is None:
                return None
            record.executed = f"pixel-goal: {len(moves)} moves"
            return _Targets(moves, wp.uv[-1:], pts_world[-1:, :2])
        count = len(pts_world) if self.asynchronous else self.config.waypoints_per_call
        targets = pts_world[:count, :2]
        if self.scene is not None:
            here = self.plant.odometry()[:2]
            if not all(self.scene.walkable.reachable(here, t) for t in targets):
                return None
        record.executed = f"trajectory: {len(targets)} of {len(pts_world)} waypoints"
        return _Targets(targets, wp.uv[: len(targets)], targets)

    def _plan(self, wp: Waypoints, targets: np.ndarray) -> Plan:
        """The controller's plan: ``targets`` (odometry frame) and the same in the base frame at
        capture (placed from the capture-time odometry pose)."""
        pose = self.conversation.placement_pose(wp.down)
        capture = np.asarray(pose if pose is not None else self.plant.odometry(), dtype=float)
        base_T_odom = invert_transform(world_T_base_from_pose2d(*capture))
        base = transform_points(base_T_odom, np.column_stack([targets, np.zeros(len(targets))]))
        return Plan(
            odom_waypoints=targets,
            base_waypoints=base[:, :2],
            capture_odom_pose=capture,
            stop_at_end=not self.asynchronous,
        )

    def _pixel_goal_moves(self, goal_xy: np.ndarray) -> np.ndarray | None:
        """The shortest-path follower of the paper's pixel-goal evaluation (Habitat's): at most
        ``max_moves_per_call`` moves of ``move_step`` m; None when the goal is unreachable."""
        assert self.scene is not None  # internal: pixel-goal mode needs a scene (checked)
        walkable = self.scene.walkable
        here = self.plant.odometry()[:2]
        goal = walkable.snap(goal_xy)
        if not walkable.reachable(here, goal):
            return None
        path = walkable.shortest_path(here, goal)
        cfg = self.config
        moves: np.ndarray = resample_path(np.asarray(path), cfg.move_step)
        return moves[: cfg.max_moves_per_call]

    def _stuck(self) -> bool:
        n = self.config.stuck_calls
        if len(self.calls) < n:
            return False
        last = self.calls[-1].pose_after or self.calls[-1].pose_before
        recent = [c.pose_before[:2] for c in self.calls[-n:]] + [last[:2]]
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


class _Targets(NamedTuple):
    """Waypoints to follow (N, 2) odometry frame; the (K, 2) pixels whose deprojection the
    waypoint error measures and their (K, 2) odometry-frame waypoints."""

    targets: np.ndarray
    uv: np.ndarray
    measured_xy: np.ndarray


#: The call outcomes that end an episode.
_ENDS: dict[CallOutcome, Termination] = {
    CallOutcome.STOP: Termination.STOP,
    CallOutcome.PARSE_FAILURE: Termination.PARSE_FAILURE,
}
