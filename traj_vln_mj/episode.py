"""The episode loop: the paper's two-stage conversation driving the G1 through a scene.

Per planner call: render the forward (``neck``) view, give the planner the instruction, up to
``history_count`` earlier forward views sampled uniformly over the past and the current view;
parse its stage-1 answer. ``STOP`` ends the episode, arrows turn in place by 15 degrees each, ``↓``
renders the down-looking (``head``) RGB-D view and asks stage 2 for a pixel trajectory, which is
parsed, deprojected with the head depth and the robot's BELIEVED ``base_T_cam`` into base-frame
waypoints and executed by the real-robot follower through the simulated plant.

Execution modes: ``trajectory`` follows the first ``waypoints_per_call`` waypoints (the paper's best
is 1); ``pixel-goal`` takes the final point as a goal and walks the grid's shortest path to it, at
most ``max_moves_per_call`` 0.25 m moves (the paper's pixel-goal evaluation).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.control.follower import FollowerConfig, Twist, WaypointFollower, turn_twist
from traj_vln_mj.errors import EpisodeError, PlanParseError, TrajVlnError
from traj_vln_mj.geometry import (
    denormalize_pixels,
    deproject_pixels,
    resample_path,
    transform_points,
)
from traj_vln_mj.grammar import LookDown, Stop, Turn, parse_stage1, parse_trajectory
from traj_vln_mj.grounding import ground_instruction, object_goal
from traj_vln_mj.metrics import EpisodeMetrics, MetricsConfig, compute_metrics
from traj_vln_mj.planners.base import Planner, Privileged, Stage1Request, Stage2Request
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.robot.mounts import believed_intrinsics
from traj_vln_mj.sensors import Frame

EXECUTION_MODES = ("auto", "trajectory", "pixel-goal")


@dataclass(frozen=True, kw_only=True)
class EpisodeConfig:
    """Settings of one episode (saved with every run)."""

    max_calls: int = 80
    waypoints_per_call: int = 1
    max_moves_per_call: int = 8
    move_step: float = 0.25
    execution: str = "auto"
    max_parse_retries: int = 2
    stuck_calls: int = 12
    stuck_distance: float = 0.25
    max_steps_per_call: int = 200
    forward_camera: str = G1.NECK_CAMERA
    down_camera: str = G1.HEAD_CAMERA
    follower: FollowerConfig = field(default_factory=FollowerConfig)
    video_every: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.execution not in EXECUTION_MODES:
            raise EpisodeError(
                f"execution {self.execution!r} is not one of {', '.join(EXECUTION_MODES)}"
            )
        for name in ("max_calls", "waypoints_per_call", "max_moves_per_call"):
            if getattr(self, name) < 1:
                raise EpisodeError(f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class CallRecord:
    """Everything about one planner call, as recorded in ``episode.json``."""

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
    attempts: int = 1
    wall_s: dict[str, float] = field(default_factory=dict)
    # not serialised: the requests the planner was given (for datasets and the video)
    stage1_request: Stage1Request | None = field(default=None, repr=False)
    stage2_request: Stage2Request | None = field(default=None, repr=False)
    down_frame: Frame | None = field(default=None, repr=False)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (requests and frames left out)."""
        out = asdict(replace(self, stage1_request=None, stage2_request=None, down_frame=None))
        for key in ("stage1_request", "stage2_request", "down_frame"):
            out.pop(key)
        return out


@dataclass
class EpisodeResult:
    """The outcome of :func:`run_episode`."""

    termination: str
    calls: list[CallRecord]
    poses: np.ndarray  # (N, 4): sim time, x, y, yaw
    metrics: EpisodeMetrics | None
    goal: np.ndarray | None
    subgoals: list[list[float]]
    instruction: str
    out_dir: Path | None = None
    timing: dict[str, float] = field(default_factory=dict)
    reference_path: np.ndarray | None = None


class _Clock:
    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        self.totals[key] = self.totals.get(key, 0.0) + seconds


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


def resolve_goal(
    scene, *, episode=None, instruction: str | None = None, goal_xy=None
) -> tuple[np.ndarray | None, list[np.ndarray], str]:
    """(goal, subgoals, instruction) from an episode, an explicit goal or grounding."""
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
        return goal, [goal], text
    if episode is not None and instruction is None:
        goal = np.asarray(episode.goals[0], dtype=np.float64)
        return goal, [goal], text
    objects = ground_instruction(text, scene.objects)
    subgoals = [object_goal(o, walkable) for o in objects]
    return subgoals[-1], subgoals, text


def run_episode(
    scene_or_world,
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
    """Run one episode; write the run folder when ``out_dir`` is given (see :mod:`recorder`)."""
    from traj_vln_mj.world import World, build_world

    config = config or EpisodeConfig()
    own_world = not isinstance(scene_or_world, World)
    world = build_world(scene_or_world, seed=config.seed) if own_world else scene_or_world
    scene = world.scene
    try:
        goal_pt, subgoals, text = resolve_goal(
            scene, episode=episode, instruction=instruction, goal_xy=goal
        )
        start_pose = _resolve_start(scene, episode, start)
        recorder = None
        if out_dir is not None:
            from traj_vln_mj.recorder import RunRecorder

            recorder = RunRecorder(Path(out_dir), video=video)
        loop = _Loop(
            world,
            planner,
            config,
            text,
            goal_pt,
            subgoals,
            believed_mounts,
            recorder,
            on_call,
            progress,
        )
        try:
            result = loop.run(start_pose, episode)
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
        world,
        planner,
        config,
        instruction,
        goal,
        subgoals,
        believed_mounts,
        recorder,
        on_call,
        progress,
    ) -> None:
        self.world = world
        self.planner = planner
        self.config = config
        self.instruction = instruction
        self.goal = goal
        self.subgoals = subgoals
        self.believed = believed_mounts
        self.recorder = recorder
        self.on_call = on_call
        self.progress = progress
        self.follower = WaypointFollower(config.follower)
        self.poses: list[tuple[float, float, float, float]] = []
        self.history: list[np.ndarray] = []
        self.calls: list[CallRecord] = []
        self.parse_failures = 0
        self.clock = _Clock()
        mode = config.execution
        if mode == "auto":
            mode = "pixel-goal" if getattr(planner, "name", "") == "pixel-goal" else "trajectory"
        self.mode = mode
        self._last_down: tuple[np.ndarray, np.ndarray] | None = None
        self._step_count = 0
        self.reference: np.ndarray | None = None
        self.episode_reference: np.ndarray | None = None

    # -- top level --------------------------------------------------------------------------------

    def run(self, start_pose: np.ndarray, episode) -> EpisodeResult:
        wall0 = time.perf_counter()
        plant = self.world.plant
        plant.reset(start_pose)
        self.world.sensors.reseed(self.config.seed)
        if episode is not None and self.goal is not None and self._episode_goal(episode):
            self.episode_reference = np.asarray(episode.reference_path, dtype=np.float64)
        self._log_pose()
        self.planner.reset(self.instruction)
        termination = "max_calls"
        for index in range(self.config.max_calls):
            record = CallRecord(index=index, pose_before=plant.pose2d.tolist())
            try:
                outcome = self._call(record)
            except TrajVlnError as exc:
                record.error = f"{type(exc).__name__}: {exc}"
                outcome = "planner_error"
            record.pose_after = plant.pose2d.tolist()
            self.calls.append(record)
            if self.on_call is not None:
                self.on_call(record)
            self._report(record)
            if outcome in ("stop", "parse_failure", "planner_error"):
                termination = outcome
                break
            if self._stuck():
                termination = "stuck"
                break
        wall = time.perf_counter() - wall0
        self.clock.add("total", wall)
        poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4)
        metrics = None
        if self.goal is not None:
            walkable = self.world.scene.walkable
            reference = episode.reference_path if episode is not None else None
            if reference is None:
                reference = reference_through(walkable, poses[0, 1:3], self.subgoals)
            self.reference = np.asarray(reference, dtype=np.float64)
            # VLN-CE's measures on the executed base path logged the way a VLN-CE agent logs it:
            # one position per 0.25 m forward step (arc-length resampling, start and end kept)
            measure = MetricsConfig()
            positions = poses[:, 1:3]
            if measure.path_sampling_m is not None:
                positions = resample_path(positions, measure.path_sampling_m, include_start=True)
            metrics = compute_metrics(
                positions=positions,
                goal=self.goal,
                geodesic=walkable.geodesic_distance,
                reference_path=np.asarray(reference),
                called_stop=termination == "stop",
                collisions=plant.collisions,
                planner_calls=len(self.calls),
                parse_failures=self.parse_failures,
                wall_time_s=wall,
                sim_time_s=float(self.world.data.time),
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
        )

    def _episode_goal(self, episode) -> bool:
        """True when the goal in use is the episode's own (its reference path then applies)."""
        return bool(np.allclose(np.asarray(episode.goals[0])[:2], self.goal[:2]))

    # -- one planner call -------------------------------------------------------------------------

    def _privileged(self, down: Frame | None = None) -> Privileged:
        base_T_cam = None
        if down is not None:
            base_T_cam = self.world.base_T_cam(self.config.down_camera, self.believed)
        return Privileged(
            base_pose2d=self.world.plant.pose2d,
            goal=self.goal,
            down_frame=down,
            base_T_cam=base_T_cam,
            scene=self.world.scene,
            extra={"subgoals": self.subgoals, "reference_path": self.episode_reference},
        )

    def _ask(
        self, record: CallRecord, ask: Callable[[], str], parse: Callable[[str], Any], stage: str
    ):
        """Ask the planner, parse; retry malformed answers up to ``max_parse_retries`` times."""
        last_error = ""
        for attempt in range(1, self.config.max_parse_retries + 2):
            t0 = time.perf_counter()
            text = ask()
            self.clock.add("planning", time.perf_counter() - t0)
            record.wall_s[stage] = record.wall_s.get(stage, 0.0) + time.perf_counter() - t0
            record.attempts = attempt
            setattr(record, f"{stage}_text", text)
            try:
                return parse(text)
            except PlanParseError as exc:
                self.parse_failures += 1
                last_error = str(exc)
        record.error = f"PlanParseError: {last_error}"
        return None

    def _call(self, record: CallRecord) -> str:
        cfg = self.config
        images = self.planner.images
        t0 = time.perf_counter()
        forward = self.world.sensors.render(self.world.data, cfg.forward_camera, depth=False)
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
        action = self._ask(record, lambda: self.planner.stage1(req1), parse_stage1, "stage1")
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
            self._turn(action.angle_rad, record)
            record.executed = f"turn {math.degrees(action.angle_rad):+.0f} deg"
            return "turn"
        if not isinstance(action, LookDown):  # pragma: no cover - grammar returns only these
            raise EpisodeError(f"unexpected stage-1 action {action!r}")
        t0 = time.perf_counter()
        down = self.world.sensors.render(self.world.data, cfg.down_camera, depth=True)
        self.clock.add("rendering", time.perf_counter() - t0)
        record.down_frame = down
        req2 = Stage2Request(
            stage1=req1,
            stage1_answer=record.stage1_text or "",
            down=resize_rgb(down.rgb, images.rounded(images.down_size)),
            privileged=self._privileged(down),
        )
        record.stage2_request = req2
        scale = float(getattr(self.planner, "coord_scale", 1.0))
        uv_norm = self._ask(
            record,
            lambda: self.planner.stage2(req2),
            lambda t: parse_trajectory(t, scale=scale),
            "stage2",
        )
        if uv_norm is None:
            return "parse_failure"
        return self._execute_trajectory(record, uv_norm, down)

    def _execute_trajectory(self, record: CallRecord, uv_norm: np.ndarray, down: Frame) -> str:
        cfg = self.config
        uv = denormalize_pixels(uv_norm, down.intrinsics)
        base_T_cam = self.world.base_T_cam(cfg.down_camera, self.believed)
        k_believed = believed_intrinsics(self.believed, cfg.down_camera, down.intrinsics)
        pts_base = deproject_pixels(uv, down.depth, k_believed, base_T_cam)
        ok = np.all(np.isfinite(pts_base), axis=1)
        record.pixels_norm = uv_norm.tolist()
        record.pixels = uv.tolist()
        record.skipped_pixels = int((~ok).sum())
        pts_base = pts_base[ok]
        world_T_base = self.world.world_T_base()
        pts_world = transform_points(world_T_base, pts_base) if len(pts_base) else pts_base
        record.waypoints_base = pts_base.tolist()
        record.waypoints_world = pts_world.tolist()
        self._last_down = (down.rgb, uv[ok])
        if len(pts_world) == 0:
            record.executed = "nothing (no valid depth under the trajectory)"
            return "empty"
        if self.mode == "pixel-goal":
            goal_xy = self.world.scene.walkable.snap(pts_world[-1, :2])
            # the shortest-path follower of the paper's pixel-goal evaluation (Habitat's)
            path = self.world.scene.walkable.shortest_path(self.world.plant.pose2d[:2], goal_xy)
            targets = resample_path(np.asarray(path), cfg.move_step)[: cfg.max_moves_per_call]
            record.executed = f"pixel-goal: {len(targets)} moves"
        else:
            targets = pts_world[: cfg.waypoints_per_call, :2]
            record.executed = f"trajectory: {len(targets)} of {len(pts_world)} waypoints"
        before = self.world.plant.collisions
        self._follow(targets)
        record.collisions = self.world.plant.collisions - before
        return "moved"

    # -- execution through the real-robot controller ----------------------------------------------

    def _follow(self, targets: np.ndarray) -> None:
        self.follower.set_waypoints(targets)
        for _ in range(self.config.max_steps_per_call):
            twist = self.follower.step(self.world.plant.pose2d)
            if twist is None:
                return
            if not self._apply(twist):
                return

    def _turn(self, angle: float, record: CallRecord) -> None:
        target = self.world.plant.pose2d[2] + angle
        for _ in range(self.config.max_steps_per_call):
            twist = turn_twist(self.world.plant.pose2d[2], target, self.config.follower)
            if twist is None:
                return
            self._apply(twist)

    def _apply(self, twist: Twist) -> bool:
        """One control period; False when the plant refused the whole move (blocked)."""
        t0 = time.perf_counter()
        before = self.world.plant.pose2d
        step = self.world.plant.apply(twist, self.config.follower.dt)
        self.clock.add("control", time.perf_counter() - t0)
        self._log_pose()
        self._step_count += 1
        if self._step_count % max(1, self.config.video_every) == 0:
            t0 = time.perf_counter()
            if self.recorder is not None and self.recorder.video:
                fwd = self.world.sensors.render(
                    self.world.data, self.config.forward_camera, depth=False
                )
                self._video(fwd.rgb)
            self.clock.add("rendering", time.perf_counter() - t0)
        moved = np.linalg.norm(step.pose2d[:2] - before[:2]) > 1e-6 or abs(twist.wz) > 0
        return not (step.collided and not moved)

    def _log_pose(self) -> None:
        x, y, yaw = self.world.plant.pose2d
        self.poses.append((float(self.world.data.time), float(x), float(y), float(yaw)))

    def _video(self, forward_rgb: np.ndarray) -> None:
        if self.recorder is not None and self.recorder.video:
            self.recorder.add_video_frame(
                forward_rgb, self._last_down, time_s=float(self.world.data.time), calls=self.calls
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
        if self.goal is not None:
            d = self.world.scene.walkable.geodesic_distance(np.array([x, y]), self.goal[:2])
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
