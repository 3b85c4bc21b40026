"""The run folder of an episode: what a researcher looks at afterwards.

- ``episode.json``: the resolved config, every planner call (raw text, parsed plan, pixels, 3D
  waypoints in base and world frames, poses), the base poses over time, the termination reason;
- ``metrics.json`` (when a goal is known): NE, OS, SR, SPL, nDTW, SDTW, path length, collisions,
  planner calls, wall and simulated time, and how the measures were computed (``dtw``: fastdtw or
  exact; ``path_sampling_m``: the executed path's resampling, see :mod:`traj_vln_mj.metrics`);
- ``video.mp4``: forward view | down-looking view with the planned trajectory drawn, over a caption
  strip (call index, simulated time, the planner's raw answer, what was executed); one frame per
  :data:`VIDEO_PERIOD_S` of simulated time, played at :data:`VIDEO_FPS` (4x real time);
- ``map.png``: top-down walkable map with the labelled objects, the reference path (blue), the
  executed path (red), start (green), goal and its success circle (yellow), a scale bar and a
  legend (:func:`traj_vln_mj.viz.topdown.draw_topdown`).

Everything is written into a hidden sibling folder and renamed into place at the end, so an
interrupted run leaves no half-written run folder. A signal (:mod:`traj_vln_mj.interrupts`) that
arrives while the folder is written does not stop the writing: the video stops at its next frame
(``episode.json``'s ``video_cut`` says so) and ``episode.json`` names the signal (``signal``).
"""

from __future__ import annotations

import contextlib
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from traj_vln_mj.atomic import atomic_write_json, commit, temp_dir
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.image_io import atomic_write_png
from traj_vln_mj.interrupts import received, received_name
from traj_vln_mj.viz.caption import caption_for, draw_caption, draw_placeholder, label_panel
from traj_vln_mj.viz.topdown import draw_topdown

if TYPE_CHECKING:  # the episode loop drives the recorder
    from imageio.core.format import Format

    from traj_vln_mj.episode import CallRecord, EpisodeResult
    from traj_vln_mj.scene.episodes import Episode
    from traj_vln_mj.scene.loader import Scene

#: The latest look-down: (down RGB (h, w, 3) uint8, its pixel trajectory (k, 2)).
LastDown = tuple[np.ndarray, np.ndarray]

#: Simulated seconds per video frame (the loop renders every 4 control periods of 0.1 s).
VIDEO_PERIOD_S = 0.4
#: Playback rate of video.mp4: 10 frames/s of 0.4 simulated s each = 4x real time.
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


def planner_config(planner: object) -> dict[str, Any]:
    """What ``episode.json`` records about the planner under ``config.planner``: its name, the
    (width, height) each image reaches the MODEL at (``images.model_sizes()``: after the VLM
    processor's own resize, not only the loop's rounding) and the planner's ``run_config()`` if it
    has one (VLM: checkpoint, token budgets, greedy decoding)."""
    out: dict[str, Any] = {"name": getattr(planner, "name", type(planner).__name__)}
    images = getattr(planner, "images", None)
    if images is not None and hasattr(images, "model_sizes"):
        out["image_sizes"] = images.model_sizes()
    describe = getattr(planner, "run_config", None)
    if callable(describe):
        out.update(describe())
    return out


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
        self.tmp = temp_dir(out_dir.parent, prefix=f".{out_dir.name}.tmp-")  # umask's mode
        self.video = video
        self._writer: Format.Writer | None = None
        self._placeholder: np.ndarray | None = None
        # video frames on the fixed simulated-time grid, waiting for their call to finish (the
        # caption says what the call executed): (forward, last_down, call index, time)
        self._pending: list[tuple[np.ndarray, Any, int, float | None]] = []
        self._next_tick = 0
        self._latest: tuple[np.ndarray, Any, int, float | None] | None = None
        self._latest_emitted = False
        self._held: tuple[np.ndarray, Any, int, float | None] | None = None
        self._calls: list = []
        self._frames_written = 0
        #: True once a signal stopped the video before its last frame.
        self.video_cut = False

    def add_video_frame(
        self,
        forward_rgb: np.ndarray,
        last_down: LastDown | None,
        *,
        time_s: float | None = None,
        calls: list | None = None,
    ) -> None:
        """Offer the forward view at simulated time ``time_s`` (s) to the video.

        ``last_down`` is (down RGB, pixel trajectory (k, 2)) of the latest look-down or None;
        ``calls`` is the loop's list of finished ``CallRecord``s (the frame belongs to call
        ``len(calls)``). Frames are kept on a fixed grid of :data:`VIDEO_PERIOD_S`: the first
        offer at or after each grid time is used, a skipped grid time repeats the previous frame,
        later offers within a period are dropped (the last one is shown at the end if it was
        never shown). Without ``time_s`` every offer is a frame. A frame is written once its call
        finished, captioned by :func:`traj_vln_mj.viz.caption.caption_for`.
        """
        if calls is not None:
            self._calls = calls
        entry = (forward_rgb, last_down, len(self._calls), time_s)
        self._latest, self._latest_emitted = entry, False
        if time_s is None:
            self._emit(entry)
        else:
            tick = int(np.floor(time_s / VIDEO_PERIOD_S + 1e-6))
            if tick >= self._next_tick:
                if self._held is not None:  # hold the last frame over skipped grid times
                    self._pending.extend([self._held] * (tick - self._next_tick))
                self._emit(entry)
                self._next_tick = tick + 1
        self._flush(len(self._calls))

    def _emit(self, entry: tuple[np.ndarray, LastDown | None, int, float | None]) -> None:
        self._pending.append(entry)
        self._held = entry
        self._latest_emitted = entry is self._latest

    def _flush(self, finished: int) -> None:
        """Write the pending frames whose call (index < ``finished``) is over; after a signal,
        none (the video ends at the frame before)."""
        while self._pending and self._pending[0][2] < finished:
            if received() is not None:
                self.video_cut = True
                self._pending.clear()
                return
            self._write_frame(*self._pending.pop(0))

    def compose_frame(
        self,
        forward_rgb: np.ndarray,
        last_down: LastDown | None,
        record: CallRecord | None,
        time_s: float | None,
        down_call: int | None = None,
    ) -> np.ndarray:
        """One video frame: forward | down (its trajectory drawn, labelled with the call that
        looked down, ``down_call``; or a placeholder) over the caption of ``record`` (uint8 RGB,
        (h + caption height, 2 w, 3))."""
        h, w = forward_rgb.shape[:2]
        if last_down is None:
            if self._placeholder is None or self._placeholder.shape[:2] != (h, w):
                self._placeholder = draw_placeholder(h, w)
            down = self._placeholder
        else:
            rgb, uv = last_down
            down = draw_trajectory(rgb, uv)
            if down.shape[:2] != (h, w):
                down = cv2.resize(down, (w, h))
            if down_call is not None:
                label_panel(down, f"down view of call {down_call}")
        caption = draw_caption(caption_for(record, time_s), 2 * w)
        return np.concatenate([np.concatenate([forward_rgb, down], axis=1), caption], axis=0)

    def _write_frame(
        self,
        forward_rgb: np.ndarray,
        last_down: LastDown | None,
        index: int,
        time_s: float | None,
    ) -> None:
        record = self._calls[index] if index < len(self._calls) else None
        down_call = None
        if last_down is not None:  # the call whose look-down this is (its frame's own array)
            down_call = next(
                (
                    c.index
                    for c in reversed(self._calls[: index + 1])
                    if c.down_frame is not None and c.down_frame.rgb is last_down[0]
                ),
                None,
            )
        frame = self.compose_frame(forward_rgb, last_down, record, time_s, down_call)
        self._frames_written += 1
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

    def finish_video(self, calls: list) -> None:
        """Write the frames still waiting (captioned from ``calls``, the episode's finished
        calls), the last offered view if it was never shown, and close ``video.mp4``."""
        self._calls = calls
        if self._latest is not None and not self._latest_emitted:
            self._pending.append(self._latest)  # the last call's view (e.g. its STOP)
            self._latest_emitted = True
        self._flush(len(calls) + 1)
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def finish(
        self,
        result: EpisodeResult,
        *,
        scene: Scene | None,
        episode: Episode | None,
        config: object,
        run_config: dict,
        planner: object,
    ) -> Path:
        """Write episode.json, metrics.json, map.png (and close the video); move into place."""
        try:
            if result.termination == "interrupted":  # exit now: the unfinished call's video is cut
                self._pending.clear()
                self._latest_emitted = True
            self.finish_video(result.calls)
            poses = result.poses
            payload = {
                "config": {
                    "episode": config,
                    **run_config,
                    "planner": planner_config(planner),
                    "controller": result.controller,
                },
                "scene": getattr(scene, "name", str(scene)),
                "scene_placement": scene.info()
                if scene is not None and hasattr(scene, "info")
                else None,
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
                # the robot's own estimate (what its controller read) and every twist it sent
                "odometry": {"columns": ["t", "x", "y", "yaw"], "values": result.odometry},
                "twists": {"columns": ["t", "vx", "vy", "wz"], "values": result.twists},
                "falls": result.falls,
                "collision_times": result.collision_times,
                "fall_times": result.fall_times,
                # --guard off: the onset time of every contact with an obstacle
                "contact_times": getattr(result, "contact_times", []),
                "grounded": result.grounded,
                "timing_s": result.timing,
                # the signal that interrupted the episode or arrived while this folder was written
                "signal": getattr(result, "signal", None) or received_name(),
                "video_cut": self.video_cut,
            }
            atomic_write_json(self.tmp / "episode.json", payload)
            if result.metrics is not None:
                atomic_write_json(self.tmp / "metrics.json", result.metrics.as_dict())
            reference = result.reference_path
            if scene is None:  # a robot without a simulated scene: nothing to map
                return self._move_into_place(payload)
            img = draw_topdown(
                scene.walkable,
                objects=getattr(scene, "objects", ()),
                executed_xy=poses[:, 1:3] if len(poses) else None,
                reference_xy=None if reference is None else np.asarray(reference)[:, :2],
                start=poses[0, 1:3] if len(poses) else None,
                goal=None if result.goal is None else result.goal[:2],
            )
            atomic_write_png(self.tmp / "map.png", img)
            return self._move_into_place(payload)
        except BaseException:
            self.abort()
            raise

    def _move_into_place(self, payload: dict[str, Any]) -> Path:
        if payload["signal"] is None and received_name() is not None:  # arrived while writing
            payload["signal"] = received_name()
            atomic_write_json(self.tmp / "episode.json", payload)
        if self.out_dir.exists():
            self.out_dir.rmdir()
        return commit(self.tmp, self.out_dir)

    def abort(self) -> None:
        """Drop the partial run folder."""
        if self._writer is not None:
            with contextlib.suppress(Exception):  # best effort while failing
                self._writer.close()
            self._writer = None
        shutil.rmtree(self.tmp, ignore_errors=True)
