"""The run folder of an episode: what a researcher looks at afterwards.

- ``episode.json``: the resolved config, every planner call (raw text, parsed plan, pixels, 3D
  waypoints in base and world frames, poses), the base poses over time, the termination reason;
- ``metrics.json`` (when a goal is known): NE, OS, SR, SPL, nDTW, SDTW, path length, collisions,
  planner calls, wall and simulated time;
- ``video.mp4``: forward view | down-looking view with the planned trajectory drawn;
- ``map.png``: top-down walkable map with the reference path (blue), the executed path (red),
  start (green) and goal (yellow).

Everything is written into a hidden sibling folder and renamed into place at the end, so an
interrupted run leaves no half-written run folder.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.errors import ConfigError

VIDEO_FPS = 10


def draw_trajectory(rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Copy of ``rgb`` with pixel trajectory ``uv`` (k, 2) drawn from the bottom centre."""
    img = np.ascontiguousarray(rgb.copy())
    h, w = img.shape[:2]
    pts = [(w // 2, h - 1)] + [(int(round(u)), int(round(v))) for u, v in np.asarray(uv)]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        cv2.line(img, a, b, (255, 40, 40), 2, cv2.LINE_AA)
    for p in pts[1:]:
        cv2.circle(img, p, 5, (255, 220, 0), -1, cv2.LINE_AA)
    return img


def draw_map(
    walkable, *, executed_xy, reference_xy=None, start=None, goal=None, scale: int = 4
) -> np.ndarray:
    """Top-down RGB map (world x right, y up) with paths; ``scale`` pixels per grid cell."""
    base = walkable.to_image()
    img = cv2.resize(
        base, (base.shape[1] * scale, base.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )

    def px(xy) -> np.ndarray:
        return (
            np.asarray(walkable.world_to_pixel(np.asarray(xy)[..., :2])) * scale + scale / 2
        ).astype(np.int32)

    if reference_xy is not None and len(reference_xy) > 1:
        cv2.polylines(
            img, [px(reference_xy).reshape(-1, 1, 2)], False, (40, 90, 255), 2, cv2.LINE_AA
        )
    if executed_xy is not None and len(executed_xy) > 1:
        cv2.polylines(
            img, [px(executed_xy).reshape(-1, 1, 2)], False, (230, 30, 30), 2, cv2.LINE_AA
        )
    if start is not None:
        cv2.circle(img, tuple(int(v) for v in px(start)), 6, (30, 200, 30), -1)
    if goal is not None:
        cv2.circle(img, tuple(int(v) for v in px(goal)), 7, (250, 210, 0), -1)
        radius = int(3.0 / walkable.resolution * scale)
        cv2.circle(img, tuple(int(v) for v in px(goal)), radius, (250, 210, 0), 1)
    return img


class RunRecorder:
    """Collects video frames during an episode and writes the run folder at the end."""

    def __init__(self, out_dir: Path, *, video: bool = True) -> None:
        out_dir = Path(out_dir)
        if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
            raise ConfigError(
                f"output folder {out_dir} exists and is not empty; choose another --out"
            )
        out_dir.parent.mkdir(parents=True, exist_ok=True)
        self.out_dir = out_dir
        self.tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
        self.video = video
        self._writer = None
        self._blank_down: np.ndarray | None = None

    def add_video_frame(self, forward_rgb: np.ndarray, last_down) -> None:
        """Append forward | down (with its trajectory) to the video."""
        h, w = forward_rgb.shape[:2]
        if last_down is None:
            down = np.zeros_like(forward_rgb)
        else:
            rgb, uv = last_down
            down = draw_trajectory(rgb, uv)
            if down.shape[:2] != (h, w):
                down = cv2.resize(down, (w, h))
        frame = np.concatenate([forward_rgb, down], axis=1)
        if self._writer is None:
            import imageio.v2 as imageio

            self._writer = imageio.get_writer(
                self.tmp / "video.mp4",
                fps=VIDEO_FPS,
                codec="libx264",
                quality=6,
                macro_block_size=16,
                ffmpeg_log_level="error",
            )
        self._writer.append_data(frame)

    def finish(self, result, *, scene, episode, config, run_config: dict, planner) -> Path:
        """Write episode.json, metrics.json, map.png (and close the video); move into place."""
        try:
            if self._writer is not None:
                self._writer.close()
                self._writer = None
            poses = result.poses
            payload = {
                "config": {"episode": config, **run_config},
                "scene": getattr(scene, "name", str(scene)),
                "episode_id": getattr(episode, "episode_id", None),
                "instruction": result.instruction,
                "planner": getattr(planner, "name", type(planner).__name__),
                "images": getattr(planner, "images", None),
                "goal": result.goal,
                "subgoals": result.subgoals,
                "reference_path": result.reference_path,
                "termination": result.termination,
                "calls": [c.to_json() for c in result.calls],
                "poses": {"columns": ["t", "x", "y", "yaw"], "values": poses},
                "timing_s": result.timing,
            }
            atomic_write_json(self.tmp / "episode.json", payload)
            if result.metrics is not None:
                atomic_write_json(self.tmp / "metrics.json", result.metrics.as_dict())
            reference = result.reference_path
            img = draw_map(
                scene.walkable,
                executed_xy=poses[:, 1:3] if len(poses) else None,
                reference_xy=None if reference is None else np.asarray(reference)[:, :2],
                start=poses[0, 1:3] if len(poses) else None,
                goal=None if result.goal is None else result.goal[:2],
            )
            cv2.imwrite(str(self.tmp / "map.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if self.out_dir.exists():
                self.out_dir.rmdir()
            os.replace(self.tmp, self.out_dir)
            return self.out_dir
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Drop the partial run folder."""
        if self._writer is not None:
            with contextlib.suppress(Exception):  # best effort while failing
                self._writer.close()
            self._writer = None
        shutil.rmtree(self.tmp, ignore_errors=True)
