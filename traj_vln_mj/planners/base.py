"""The planner interface every planner implements (teacher, pixel-goal, VLM, remote).

A planner answers two kinds of requests with TEXT; the episode loop parses every answer with
:mod:`traj_vln_mj.grammar`, so a checkpoint, a server and the teacher are interchangeable and the
parser is exercised on every run.

- :class:`Stage1Request`: instruction + history images + current forward view -> ``STOP`` | ``↓`` |
  a run of ``←``/``→``.
- :class:`Stage2Request`: the same conversation plus the stage-1 answer and the down-looking view ->
  ``[u1,v1] [u2,v2] ...`` (coordinates normalized with the planner's ``coord_scale``).

Images are RGB uint8 (H, W, 3) arrays exactly as the planner was given them (already resized by the
loop to the sizes of :class:`ImageConfig`, which the loop records). ``privileged`` carries the
simulator's truth for planners that are allowed it (the teacher); a VLM must ignore it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from traj_vln_mj.geometry import round_to_multiple


class ExecutionMode(StrEnum):
    """How the loop executes a stage-2 trajectory.

    ``trajectory``: follow the first ``waypoints_per_call`` deprojected waypoints (the paper's
    best is 1). ``pixel-goal``: take the final point as a goal and walk the grid's shortest path
    to it, at most ``max_moves_per_call`` 0.25 m moves (the paper's pixel-goal evaluation).
    ``auto``: the planner's own :attr:`Planner.execution`.
    """

    AUTO = "auto"
    TRAJECTORY = "trajectory"
    PIXEL_GOAL = "pixel-goal"


@dataclass(frozen=True, kw_only=True)
class ImageConfig:
    """Image sizes (width, height) a planner wants, before rounding to ``patch_multiple``.

    Defaults are the paper's: 8 history frames at 392x392, current and down-looking views at
    640x480; sides are rounded to the backbone's merged patch multiple (32 for Qwen3-VL, 28 for
    Qwen2.5-VL). ``min_pixels`` / ``max_pixels`` are the VLM processor's pixel-count limits (None:
    none): the processor resizes an image outside them (Qwen3-VL upscales anything under 256x256
    pixels), so :meth:`model_size` rather than :meth:`rounded` is what the model receives.
    """

    history_count: int = 8
    history_size: tuple[int, int] = (392, 392)
    current_size: tuple[int, int] = (640, 480)
    down_size: tuple[int, int] = (640, 480)
    patch_multiple: int = 32
    min_pixels: int | None = None
    max_pixels: int | None = None

    def rounded(self, size: tuple[int, int]) -> tuple[int, int]:
        """``size`` with both sides rounded to the nearest multiple of ``patch_multiple``."""
        return (
            round_to_multiple(size[0], self.patch_multiple),
            round_to_multiple(size[1], self.patch_multiple),
        )

    def model_size(self, size: tuple[int, int]) -> tuple[int, int]:
        """(width, height) the model receives for an image sent at ``rounded(size)``.

        With pixel limits, the Qwen-VL image processor's own ``smart_resize`` rule (sides multiple
        of ``patch_multiple``, pixel count within ``[min_pixels, max_pixels]``, aspect kept) applied
        to the rounded size; transformers is imported only then.
        """
        width, height = self.rounded(size)
        if self.min_pixels is None and self.max_pixels is None:
            return width, height
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

        height, width = smart_resize(
            height,
            width,
            factor=self.patch_multiple,
            min_pixels=self.min_pixels or 0,
            max_pixels=self.max_pixels or height * width,
        )
        return width, height

    def model_sizes(self) -> dict[str, tuple[int, int]]:
        """:meth:`model_size` of the history, current and down-looking images."""
        return {
            "history": self.model_size(self.history_size),
            "current": self.model_size(self.current_size),
            "down": self.model_size(self.down_size),
        }


@dataclass(frozen=True, kw_only=True)
class Privileged:
    """Simulator truth handed to planners that may use it (the teacher). Frames: world, z up.

    ``base_pose2d``: (x, y, yaw) of the robot base. ``goal``: (3,) goal position or None.
    ``down_frame``: the full-resolution down-looking :class:`~traj_vln_mj.sensors.Frame` (stage 2
    only). ``base_T_cam``: the down-looking camera in the base frame as the ROBOT believes it.
    ``scene``: the :class:`~traj_vln_mj.scene.Scene` (walkable grid, objects). ``subgoals``:
    the grounded objects' goal points (world, (3,) each) in order. ``reference_path``: the
    episode's reference path (N, 2|3) world metres when the goal is the episode's own, else None.
    """

    base_pose2d: np.ndarray
    goal: np.ndarray | None = None
    down_frame: Any = None
    base_T_cam: np.ndarray | None = None
    scene: Any = None
    subgoals: tuple[np.ndarray, ...] = ()
    reference_path: np.ndarray | None = None


@dataclass(frozen=True, kw_only=True)
class Stage1Request:
    """The first turn of a conversation."""

    instruction: str
    history: tuple[np.ndarray, ...]
    current: np.ndarray
    call_index: int = 0
    privileged: Privileged | None = None


@dataclass(frozen=True, kw_only=True)
class Stage2Request:
    """The second turn: stage 1 plus its answer and the down-looking view."""

    stage1: Stage1Request
    stage1_answer: str
    down: np.ndarray
    privileged: Privileged | None = None


@runtime_checkable
class Planner(Protocol):
    """What the episode loop needs from a planner."""

    name: str
    images: ImageConfig
    #: The number that stands for 1.0 in this planner's trajectory text (1.0 or e.g. 1000).
    coord_scale: float
    #: How the loop executes this planner's trajectories with ``execution = auto``.
    execution: ExecutionMode

    def reset(self, instruction: str) -> None:
        """Start a new episode."""

    def stage1(self, request: Stage1Request) -> str:
        """Answer STOP, ↓ or a run of arrows (raw text, parsed by the loop)."""

    def stage2(self, request: Stage2Request) -> str:
        """Answer a pixel trajectory (raw text, parsed by the loop)."""

    def close(self) -> None:
        """Release resources (models, connections)."""


@dataclass(frozen=True, kw_only=True)
class SessionRequest:
    """One request of a batch: a stage-1 or stage-2 request of conversation ``session`` (e.g. an
    episode's key), call ``call_index`` of it. Caches are keyed on ``(session, call_index)``."""

    session: str
    call_index: int
    request: Stage1Request | Stage2Request

    @classmethod
    def of(cls, session: str, request: Stage1Request | Stage2Request) -> SessionRequest:
        """The request with its call index read from it (stage 2: its stage 1's)."""
        first = request.stage1 if isinstance(request, Stage2Request) else request
        return cls(session=session, call_index=first.call_index, request=request)


@runtime_checkable
class BatchPlanner(Planner, Protocol):
    """A planner that answers many requests of a stage at once (answers in request order)."""

    def stage1_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`Planner.stage1` of each request."""

    def stage2_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`Planner.stage2` of each request."""


def has_batch_form(planner: Any) -> bool:
    """True if ``planner`` answers batches itself (``stage1_batch`` and ``stage2_batch``)."""
    return callable(getattr(planner, "stage1_batch", None)) and callable(
        getattr(planner, "stage2_batch", None)
    )


class SequentialBatch:
    """A planner without a batch form, given one: each batch is answered one request at a time.

    Everything else (``name``, ``images``, ``reset``, ...) is the wrapped planner's.
    """

    def __init__(self, planner: Planner) -> None:
        self.planner = planner

    def __getattr__(self, name: str) -> Any:
        return getattr(self.planner, name)

    def stage1_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`Planner.stage1` of each request, in order."""
        return [self.planner.stage1(_expect(r.request, Stage1Request)) for r in requests]

    def stage2_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`Planner.stage2` of each request, in order."""
        return [self.planner.stage2(_expect(r.request, Stage2Request)) for r in requests]


_R = TypeVar("_R", "Stage1Request", "Stage2Request")


def _expect(request: Stage1Request | Stage2Request, stage: type[_R]) -> _R:
    """``request`` if it is of ``stage`` (a batch of one stage), else a TypeError."""
    if not isinstance(request, stage):
        raise TypeError(f"a {stage.__name__} batch holds a {type(request).__name__}")
    return request


def batched(planner: Planner) -> BatchPlanner:
    """``planner`` itself if it has a batch form, else :class:`SequentialBatch` around it."""
    return planner if has_batch_form(planner) else SequentialBatch(planner)  # type: ignore[return-value]
