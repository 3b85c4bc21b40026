"""The teacher planner: the paper's own supervision, computed from the geodesic path.

It is privileged (it reads :class:`~traj_vln_mj.planners.base.Privileged`: the base pose, the goal
or the ordered subgoals, the scene's walkable grid and the full down-looking RGB-D frame) and
answers in exactly the text a fine-tuned VLM would, so its answers go through the same parser:

- stage 1: ``STOP`` within ``stop_distance`` of the (last) goal; a run of arrows when the geodesic
  path leaves the view (bearing of a look-ahead point beyond ``turn_threshold``); else ``↓``;
- stage 2: the future path (resampled every ``step`` metres, as VLN-CE's 0.25 m forward actions)
  projected into the down-looking image with :func:`~traj_vln_mj.geometry.project_base_path`,
  occluded, off-image and duplicate points removed, formatted as ``[u,v] ...``.

:class:`PixelGoalPlanner` answers only the final visible point (the InternVLA-N1-style pixel goal).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from traj_vln_mj.errors import PlannerError
from traj_vln_mj.geometry import (
    normalize_pixels,
    project_base_path,
    resample_path,
    wrap_angle,
)
from traj_vln_mj.grammar import (
    LOOK_DOWN_TEXT,
    STOP_TEXT,
    TURN_STEP_DEG,
    Turn,
    format_stage1,
    format_trajectory,
)
from traj_vln_mj.planners.base import (
    ExecutionMode,
    ImageConfig,
    Privileged,
    Stage1Request,
    Stage2Request,
)

if TYPE_CHECKING:  # the scene package is heavy (mesh import); only its type is needed
    from traj_vln_mj.scene.walkable import WalkableGrid


#: The teacher answers STOP anywhere within this distance (m) of the last goal.
STOP_DISTANCE_M: Final = 0.6


class TeacherPlanner:
    """Privileged planner writing the paper's supervision. See the module doc."""

    name = "teacher"
    execution = ExecutionMode.TRAJECTORY

    def __init__(
        self,
        spec: str = "teacher",
        *,
        stop_distance: float = STOP_DISTANCE_M,
        turn_threshold_deg: float = 25.0,
        lookahead: float = 1.2,
        step: float = 0.25,
        max_distance: float = 4.0,
        min_pixel_gap: float = 8.0,
        depth_tolerance: float = 0.15,
        subgoal_radius: float = 0.8,
        clearance: float = 0.3,
        rejoin_ahead: float = 1.25,
        coord_scale: float = 1.0,
        decimals: int = 3,
        images: ImageConfig | None = None,
        **_: Any,
    ) -> None:
        self.stop_distance = stop_distance
        self.turn_threshold = math.radians(turn_threshold_deg)
        self.lookahead = lookahead
        self.step = step
        self.max_distance = max_distance
        self.min_pixel_gap = min_pixel_gap
        self.depth_tolerance = depth_tolerance
        self.subgoal_radius = subgoal_radius
        self.clearance = clearance
        self.rejoin_ahead = rejoin_ahead
        self._ref_index = 0
        self.coord_scale = coord_scale
        self.decimals = decimals
        self.images = images or ImageConfig()
        self._subgoal_index = 0

    # -- protocol ---------------------------------------------------------------------------------

    def reset(self, instruction: str) -> None:
        """New episode: start from the first subgoal and the start of the reference path."""
        self._subgoal_index = 0
        self._ref_index = 0

    def stage1(self, request: Stage1Request) -> str:
        """STOP near the goal, arrows toward the path, else ↓."""
        priv = self._privileged(request.privileged)
        pose = np.asarray(priv.base_pose2d, dtype=np.float64)
        path = self._future_path(priv)
        final = self._goals(priv)[-1]
        on_last = self._subgoal_index >= len(self._goals(priv)) - 1
        if on_last and np.linalg.norm(pose[:2] - final[:2]) <= self.stop_distance:
            return STOP_TEXT
        if len(path) == 0:
            return STOP_TEXT
        target = self._lookahead_point(path)
        bearing = wrap_angle(math.atan2(target[1] - pose[1], target[0] - pose[0]) - pose[2])
        if abs(bearing) > self.turn_threshold:
            steps = int(round(math.degrees(bearing) / TURN_STEP_DEG))
            steps = steps if steps != 0 else (1 if bearing > 0 else -1)
            return format_stage1(Turn(steps))
        return LOOK_DOWN_TEXT

    def stage2(self, request: Stage2Request) -> str:
        """The future geodesic path projected into the down-looking image (eqs. 5-10)."""
        priv = self._privileged(request.privileged)
        frame = priv.down_frame
        if frame is None:
            raise PlannerError("the teacher needs the down-looking frame in privileged.down_frame")
        pixels, points = self._visible(priv)
        if len(pixels) == 0:
            # nothing of the path is visible (e.g. it turns right at the robot's feet): step to the
            # bottom centre, the trajectory's start, so the next call sees the path again
            uv_norm = np.array([[0.5, 1.0]])
        else:
            uv_norm = normalize_pixels(self._select(pixels, points, priv), frame.intrinsics)
        return format_trajectory(uv_norm, scale=self.coord_scale, decimals=self.decimals)

    def close(self) -> None:
        """Nothing to release."""

    # -- helpers ----------------------------------------------------------------------------------

    def _select(self, pixels: np.ndarray, points: np.ndarray, priv: Privileged) -> np.ndarray:
        """The pixels to answer, of the visible path ``pixels`` (k, 2) at world ``points``."""
        return pixels

    def project(self, priv: Privileged) -> np.ndarray:
        """(k, 2) pixel coordinates of the visible future path in ``priv.down_frame``."""
        return self._visible(priv)[0]

    def _visible(self, priv: Privileged) -> tuple[np.ndarray, np.ndarray]:
        """The visible future path: (k, 2) pixels in ``priv.down_frame`` and (k, 2) world xy m."""
        frame = priv.down_frame
        path = self._future_path(priv)
        if len(path) == 0:
            return np.zeros((0, 2)), np.zeros((0, 2))
        floor_z = float(getattr(priv.scene, "floor_z", 0.0) or 0.0)
        pts = np.concatenate([path, np.full((len(path), 1), floor_z)], axis=1)
        res = project_base_path(
            pts,
            frame.world_T_cam,
            frame.intrinsics,
            depth=frame.depth,
            depth_tolerance=self.depth_tolerance,
            min_pixel_gap=self.min_pixel_gap,
        )
        # keep the visible prefix: a point seen again behind an occluder is not part of a
        # trajectory the robot can draw from the bottom centre
        points = path[res.kept]
        if len(res.kept) == 0:
            return res.pixels, points
        hidden = [i for i, r in enumerate(res.reasons) if r == "occluded" and i > res.kept[0]]
        if not hidden:
            return res.pixels, points
        prefix = res.kept < hidden[0]
        return res.pixels[prefix], points[prefix]

    @staticmethod
    def _privileged(priv: Privileged | None) -> Privileged:
        if priv is None or priv.scene is None:
            raise PlannerError(
                "the teacher is a privileged planner: the episode loop must pass the scene, pose "
                "and goal (it does for every built-in run); use a VLM planner without them"
            )
        return priv

    @staticmethod
    def _goals(priv: Privileged) -> list[np.ndarray]:
        subgoals = priv.subgoals
        if subgoals is not None and len(subgoals):
            return [np.asarray(g, dtype=np.float64) for g in subgoals]
        if priv.goal is None:
            raise PlannerError(
                "the teacher needs a goal: an episode, --goal X Y, or an instruction "
                "naming objects of the scene"
            )
        return [np.asarray(priv.goal, dtype=np.float64)]

    def _future_path(self, priv: Privileged) -> np.ndarray:
        """The path ahead, resampled every ``step`` m and capped at ``max_distance``.

        With an episode's reference path (``priv.reference_path``) that is the rest of
        the reference (the paper's future poses) from ``rejoin_ahead`` metres on, reached by a
        clearance-keeping geodesic; otherwise the geodesic through the remaining subgoals.
        """
        pose = np.asarray(priv.base_pose2d, dtype=np.float64)
        reference = priv.reference_path
        if reference is not None and len(reference) >= 2:
            path = self._reference_ahead(priv, pose, np.asarray(reference, dtype=np.float64))
        else:
            path = self._geodesic_ahead(priv, pose)
        if len(path) == 0:
            return np.zeros((0, 2))
        pts = resample_path(np.vstack([pose[None, :2], path]), self.step)
        dist = np.cumsum(np.linalg.norm(np.diff(np.vstack([pose[:2], pts]), axis=0), axis=1))
        return (
            pts[dist <= self.max_distance + 1e-9] if np.any(dist <= self.max_distance) else pts[:1]
        )

    def _reference_ahead(
        self, priv: Privileged, pose: np.ndarray, reference: np.ndarray
    ) -> np.ndarray:
        ref = resample_path(reference[:, :2], self.step)
        ref = np.vstack([reference[:1, :2], ref])
        window = ref[self._ref_index : self._ref_index + int(3.0 / self.step) + 1]
        k = self._ref_index + int(np.argmin(np.linalg.norm(window - pose[:2], axis=1)))
        self._ref_index = k
        # the next metres by a clearance-keeping geodesic to a reference point further on (the
        # reference itself is a shortest path and grazes every corner), then the reference
        rejoin = min(k + int(round(self.rejoin_ahead / self.step)), len(ref) - 1)
        bridge = self._shortest_path(priv.scene.walkable, pose[:2], ref[rejoin])
        if len(bridge) == 0:
            return self._geodesic_ahead(priv, pose)
        return np.vstack([bridge, ref[rejoin + 1 :]])

    def _geodesic_ahead(self, priv: Privileged, pose: np.ndarray) -> np.ndarray:
        goals = self._goals(priv)
        while (
            self._subgoal_index < len(goals) - 1
            and np.linalg.norm(pose[:2] - goals[self._subgoal_index][:2]) < self.subgoal_radius
        ):
            self._subgoal_index += 1
        pieces: list[np.ndarray] = []
        start = pose[:2]
        for goal in goals[self._subgoal_index :]:
            piece = self._shortest_path(priv.scene.walkable, start, goal[:2])
            if len(piece) == 0:
                break
            pieces.append(piece if not pieces else piece[1:])
            start = piece[-1]
            if sum(_length(p) for p in pieces) > self.max_distance + self.lookahead:
                break
        return np.concatenate(pieces) if pieces else np.zeros((0, 2))

    def _shortest_path(self, grid: WalkableGrid, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Geodesic path that keeps ``clearance`` metres from obstacles where there is room."""
        try:
            path = grid.safe_path(start, goal, clearance=self.clearance)
        except ValueError:
            return np.zeros((0, 2))
        path = np.asarray(path, dtype=np.float64).reshape(-1, 2)
        return path if len(path) and np.linalg.norm(path[-1] - goal) < 0.3 else np.zeros((0, 2))

    def _lookahead_point(self, path: np.ndarray) -> np.ndarray:
        idx = min(len(path) - 1, max(0, int(round(self.lookahead / self.step)) - 1))
        return path[idx]


class PixelGoalPlanner(TeacherPlanner):
    """Teacher answering one point: the pixel-goal baseline (Table II).

    The point is the farthest visible point of the path ahead that the robot reaches in a straight
    line keeping ``straight_clearance`` m from obstacles (the first visible point if none does).
    Its execution walks the grid's shortest path to the point in 0.25 m moves; a goal beyond a
    bend would make that path hug the inside corner, and the chords between the moves cut it.
    """

    name = "pixel-goal"
    execution = ExecutionMode.PIXEL_GOAL

    def __init__(self, spec: str = "pixel-goal", *, straight_clearance: float = 0.1, **kw: Any):
        super().__init__(spec, **kw)
        self.straight_clearance = straight_clearance

    def _select(self, pixels: np.ndarray, points: np.ndarray, priv: Privileged) -> np.ndarray:
        grid = priv.scene.walkable
        start = np.asarray(priv.base_pose2d, dtype=np.float64)[:2]
        for k in range(len(points) - 1, 0, -1):
            if straight_clearance(grid, start, points[k]) >= self.straight_clearance:
                return pixels[k : k + 1]
        return pixels[:1]


def straight_clearance(
    grid: WalkableGrid, a_xy: np.ndarray, b_xy: np.ndarray, skip: float = 0.1
) -> float:
    """Least clearance (m, :attr:`WalkableGrid.clearance`) along the segment a -> b, world xy m.

    Points within ``skip`` m of ``a`` (the robot's own position, possibly next to a wall) are
    left out; 0 where the segment leaves the grid or crosses a non-free cell.
    """
    a, b = np.asarray(a_xy, dtype=np.float64), np.asarray(b_xy, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    n = max(2, int(np.ceil(length / (0.25 * grid.resolution))) + 1)
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    pts = pts[np.linalg.norm(pts - a, axis=1) >= min(skip, length)]
    ij = grid.world_to_cell(pts)
    if not np.all(grid.in_bounds(ij)):
        return 0.0
    return float(grid.clearance[ij[:, 0], ij[:, 1]].min())


def _length(path: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0
