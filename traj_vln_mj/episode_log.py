"""What an episode leaves behind: the per-period log, the video frames and the truth measures.

:class:`EpisodeLog` records every control period (the TRUE base pose where the plant knows it,
else odometry; the odometry; every twist sent; the times of collisions and falls) and adds a
video frame every ``video_every`` periods. The measures compare what the robot did with the
simulator's truth: :func:`turn_record` (a turn's settled yaw and overshoot),
:func:`stop_overshoot` (how far past its last waypoint the robot came to rest),
:func:`waypoint_error` (the robot's waypoints against the true deprojection) and
:func:`episode_metrics` (VLN-CE's measures plus those pooled over the calls). Poses are rows
``(t, x, y, yaw)``: seconds on the plant's clock, metres and radians, world (truth) or odometry
frame as named.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from traj_vln_mj.control.base import Plant, PlantStep
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.conversation import CallRecord
from traj_vln_mj.errors import PlantError
from traj_vln_mj.geometry import (
    deproject_pixels,
    invert_transform,
    resample_path,
    transform_points,
    world_T_base_from_pose2d,
)
from traj_vln_mj.metrics import EpisodeMetrics, MetricsConfig, compute_metrics, mean_max
from traj_vln_mj.sensors import Frame, FrameSource

if TYPE_CHECKING:
    from traj_vln_mj.recorder import RunRecorder

Row = tuple[float, float, float, float]


class WallClock:
    """Wall seconds per activity (``planning``, ``control``, ``rendering``, ``total``)."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def add(self, key: str, seconds: float) -> None:
        """Add ``seconds`` to ``key``."""
        self.totals[key] = self.totals.get(key, 0.0) + seconds


class VideoLog:
    """The episode video: the forward view beside the last down view with its trajectory."""

    def __init__(
        self,
        recorder: RunRecorder | None,
        frames: FrameSource,
        *,
        forward_camera: str,
        every: int,
        calls: list[CallRecord],
    ) -> None:
        self.recorder = recorder
        self.frames = frames
        self.forward_camera = forward_camera
        self.every = max(1, every)
        self.calls = calls
        #: The last down view and its valid trajectory pixels (drawn beside the forward view).
        self.last_down: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def on(self) -> bool:
        """True when a video is being written."""
        return self.recorder is not None and bool(self.recorder.video)

    def add(self, forward_rgb: np.ndarray, time_s: float) -> None:
        """One video frame of ``forward_rgb`` at ``time_s``."""
        if self.recorder is not None and self.on:
            self.recorder.add_video_frame(
                forward_rgb, self.last_down, time_s=time_s, calls=self.calls
            )

    def render(self, time_s: float) -> None:
        """Render the forward view now and add it."""
        if self.on:
            self.add(self.frames.frame(self.forward_camera, depth=False).rgb, time_s)


class EpisodeLog:
    """The per-period record of one episode (see the module doc)."""

    def __init__(self, plant: Plant, true_pose: Callable[[], np.ndarray], video: VideoLog) -> None:
        self.plant = plant
        self.true_pose = true_pose
        self.video = video
        self.clock = WallClock()
        self.poses: list[Row] = []
        self.odometry: list[Row] = []
        self.twists: list[Row] = []
        self.collision_times: list[float] = []
        self.fall_times: list[float] = []
        self.falls = 0
        self.fell = False
        self.steps = 0

    def log_pose(self) -> None:
        """Log the true (or odometry) pose and the odometry now."""
        t = float(self.plant.time)
        x, y, yaw = self.true_pose()
        self.poses.append((t, float(x), float(y), float(yaw)))
        ox, oy, oyaw = self.plant.odometry()
        self.odometry.append((t, float(ox), float(oy), float(oyaw)))

    def sent(self, twist: Twist) -> None:
        """A twist goes out now."""
        self.twists.append((float(self.plant.time), twist.vx, twist.vy, twist.wz))

    def after_step(self, step: PlantStep) -> bool:
        """Log a control period's outcome (and a video frame every ``video_every``); False when
        the robot fell."""
        self.log_pose()
        self.steps += 1
        if step.collided:
            self.collision_times.append(float(self.plant.time))
        if step.fell:
            self.falls += 1
            self.fell = True
            self.fall_times.append(float(self.plant.time))
            return False
        if self.steps % self.video.every == 0:
            t0 = time.perf_counter()
            self.video.render(float(self.plant.time))
            self.clock.add("rendering", time.perf_counter() - t0)
        return True

    def last_odometry(self) -> np.ndarray:
        """The odometry now, or the last logged one when the robot link has failed."""
        try:
            return self.plant.odometry()
        except PlantError:
            return np.asarray(self.odometry[-1][1:], dtype=np.float64)

    def arrays(self) -> LogArrays:
        """The log as arrays."""
        return LogArrays(
            poses=np.asarray(self.poses, dtype=np.float64).reshape(-1, 4),
            odometry=np.asarray(self.odometry, dtype=np.float64).reshape(-1, 4),
            twists=np.asarray(self.twists, dtype=np.float64).reshape(-1, 4),
        )


class LogArrays(NamedTuple):
    """(N, 4) rows ``(t, x, y, yaw)`` of the true poses and the odometry; (M, 4) ``(t, vx, vy,
    wz)`` of every twist sent."""

    poses: np.ndarray
    odometry: np.ndarray
    twists: np.ndarray


def turn_record(
    poses: list[Row], first: int, true0: float, true_target: float, angle: float
) -> dict[str, float]:
    """A turn by ``angle`` (rad) measured on the TRUE yaws logged from row ``first - 1`` on: the
    commanded and settled yaw change, |error| and peak excursion past ``true_target`` (deg)."""
    yaws = np.unwrap(np.asarray(poses[first - 1 :], dtype=np.float64)[:, 3])
    yaws = yaws - yaws[0] + true0
    sign = 1.0 if angle >= 0 else -1.0
    overshoot = max(0.0, float(np.max(sign * (yaws - true_target))))
    settled = float(yaws[-1] - true0)
    commanded = true_target - true0
    return {
        "commanded_deg": math.degrees(commanded),
        "settled_deg": math.degrees(settled),
        "error_deg": abs(math.degrees(settled - commanded)),
        "overshoot_deg": math.degrees(overshoot),
    }


def stop_overshoot(
    true_now: np.ndarray, start_true: np.ndarray, start_odometry: np.ndarray, targets: np.ndarray
) -> float | None:
    """Signed along-track distance (m) of the settled TRUE position ``true_now`` past the last of
    ``targets`` (odometry frame, mapped into the true frame through the poses at the
    execution's start)."""
    if len(targets) == 0:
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
    return float((np.asarray(true_now)[:2] - goal) @ (track / norm))


def waypoint_error(
    down: Frame, uv: np.ndarray, robot_xy: np.ndarray, true_now: np.ndarray, odom_now: np.ndarray
) -> float | None:
    """Mean over the executed waypoints of the robot's waypoint against the truth (m).

    Each waypoint ``robot_xy`` (odometry frame) as the robot will follow it, relative to its
    odometry pose now (the execution's start), against the same pixel ``uv`` deprojected on the
    same depth map with the TRUE camera pose at capture and the true intrinsics, relative to the
    TRUE pose now; horizontal distance. None without a true camera pose.
    """
    if down.world_T_cam is None or len(uv) == 0:
        return None
    truth_world = deproject_pixels(uv, down.depth, down.intrinsics, down.world_T_cam)
    true_T = invert_transform(world_T_base_from_pose2d(*true_now))
    odo_T = invert_transform(world_T_base_from_pose2d(*odom_now))
    robot = np.column_stack([robot_xy, np.zeros(len(robot_xy))])
    a = transform_points(odo_T, robot)[:, :2]
    b = transform_points(true_T, truth_world)[:, :2]
    err = np.linalg.norm(a - b, axis=1)
    return float(np.mean(err)) if np.all(np.isfinite(err)) else None


def call_measures(calls: Iterable[CallRecord]) -> dict[str, dict[str, float] | None]:
    """The per-call truth measures pooled over the calls (``{"mean", "max"}`` or None)."""
    calls = list(calls)
    turns = [c.turn for c in calls if c.turn is not None]
    return {
        "waypoint_error_m": mean_max(c.waypoint_error_m for c in calls),
        "turn_error_deg": mean_max(t["error_deg"] for t in turns),
        "turn_overshoot_deg": mean_max(t["overshoot_deg"] for t in turns),
        "stop_overshoot_m": mean_max(c.stop_overshoot_m for c in calls),
    }


def episode_metrics(
    poses: np.ndarray,
    *,
    goal: np.ndarray,
    geodesic: Callable[..., float],
    reference: np.ndarray,
    measure: MetricsConfig,
    calls: list[CallRecord],
    counts: dict[str, Any],
) -> EpisodeMetrics:
    """VLN-CE's measures on the executed base path logged the way a VLN-CE agent logs it: one
    position per ``path_sampling_m`` forward step (arc-length resampling, start and end kept);
    ``counts``: called_stop, collisions, falls, parse_failures, wall_time_s, sim_time_s."""
    positions = poses[:, 1:3]
    if measure.path_sampling_m is not None:
        positions = resample_path(positions, measure.path_sampling_m, include_start=True)
    metrics = compute_metrics(
        positions=positions,
        goal=goal,
        geodesic=geodesic,
        reference_path=np.asarray(reference),
        planner_calls=len(calls),
        dtw=measure.dtw,
        success_distance=measure.success_distance,
        path_sampling_m=measure.path_sampling_m,
        **counts,
    )
    measures: dict[str, Any] = call_measures(calls)
    return replace(metrics, **measures)
