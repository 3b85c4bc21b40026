"""Shared test fakes: the scripted planner every episode, recorder, replay and CLI test uses."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

from traj_vln_mj.planners import ImageConfig
from traj_vln_mj.planners.base import ExecutionMode

#: A script of answers: a list (answer ``k`` for call ``k``, the last one repeated after it; an
#: answer ``None`` is returned as is) or a function of the request.
Script = Sequence[str | None] | Callable[[Any], str]

#: Raise ``exception`` at call ``number`` (1-based, counted since :meth:`reset`; ``None``: every
#: call) of ``stage``.
RaiseAt = tuple[Literal["stage1", "stage2"], int | None, BaseException]


class ScriptedPlanner:
    """A planner answering from scripts (see :data:`Script`), counting its calls.

    ``calls1`` / ``calls2``: calls of each stage since :meth:`reset` (a call that raises is
    counted); ``requests``: every stage-1 request seen, across resets.
    """

    coord_scale = 1.0

    def __init__(
        self,
        stage1: Script = ("STOP",),
        stage2: Script = ("[0.5,0.9]",),
        *,
        name: str = "scripted",
        images: ImageConfig | None = None,
        execution: ExecutionMode = ExecutionMode.TRAJECTORY,
        raise_at: RaiseAt | None = None,
    ) -> None:
        self.name = name
        self.images = images or ImageConfig(history_count=2, history_size=(64, 64))
        self.execution = execution
        self._scripts = {"stage1": _as_list(stage1), "stage2": _as_list(stage2)}
        self.raise_at = raise_at
        self.calls1 = self.calls2 = 0
        self.requests: list[Any] = []

    def reset(self, instruction: str) -> None:
        self.calls1 = self.calls2 = 0

    def stage1(self, request: Any) -> str | None:
        self.requests.append(request)
        self.calls1 += 1
        return self._answer("stage1", self.calls1, request)

    def stage2(self, request: Any) -> str | None:
        self.calls2 += 1
        return self._answer("stage2", self.calls2, request)

    def close(self) -> None:
        pass

    def _answer(self, stage: Literal["stage1", "stage2"], number: int, request: Any) -> str | None:
        raise_at = self.raise_at
        if raise_at is not None and raise_at[0] == stage and raise_at[1] in (None, number):
            raise raise_at[2]
        script = self._scripts[stage]
        if callable(script):
            return script(request)
        return script[min(number, len(script)) - 1]


def _as_list(script: Script) -> list[str | None] | Callable[[Any], str]:
    return script if callable(script) else list(script)
