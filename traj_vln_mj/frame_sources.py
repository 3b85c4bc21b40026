"""The robot's frame sources by name (:class:`~traj_vln_mj.frames.CameraSource`): what deploy's
and ``recording capture``'s ``--camera`` opens.

- ``twin``: :class:`~traj_vln_mj.twin_frames.TwinFrames`, the DDS twin's frame server at
  ``frames_url``;
- ``realsense``: :class:`~traj_vln_mj.realsense.RealsenseFrames`, live RealSense cameras by
  ``CAMERA=SERIAL`` words for the G1's head and neck cameras (``pyrealsense2`` is imported when
  the cameras are opened; without it a one-line error names the install).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from traj_vln_mj.frames import CameraSource, FrameSource
from traj_vln_mj.realsense import RealsenseFrames
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.twin_frames import TwinFrames


class FrameSourceArgs(Protocol):
    """What opening a frame source reads of an entry point's arguments."""

    @property
    def frames_url(self) -> str:
        """``--camera twin``: the twin's frame server (http://HOST:PORT)."""

    @property
    def realsense(self) -> tuple[str, ...]:
        """``--camera realsense``: ``CAMERA=SERIAL`` words for head and neck."""


def _twin_frames(args: FrameSourceArgs) -> FrameSource:
    return TwinFrames(args.frames_url)


def _realsense_frames(args: FrameSourceArgs) -> FrameSource:
    return RealsenseFrames.from_serials(args.realsense, (G1.HEAD_CAMERA, G1.NECK_CAMERA))


#: Frame sources by ``--camera`` value.
FRAME_SOURCES: dict[CameraSource, Callable[[FrameSourceArgs], FrameSource]] = {
    CameraSource.TWIN: _twin_frames,
    CameraSource.REALSENSE: _realsense_frames,
}

__all__ = ["FRAME_SOURCES", "FrameSourceArgs"]
