"""The seam between the job scheduler (:mod:`traj_vln_mj.eval.runner`) and its worker pools
(:class:`~traj_vln_mj.eval.runner.LocalPool`, :class:`~traj_vln_mj.eval.lockstep.LockstepPool`,
:class:`~traj_vln_mj.eval.ray_backend.RayPool`): the :class:`Pool` protocol, the events a pool
yields, and what every pool's workers share (their environment, why a process is gone, how a
start failure is described)."""

from __future__ import annotations

import contextlib
import os
import signal
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.eval.jobs import Job


@dataclass(frozen=True)
class Done:
    """A worker finished a job (``record`` is its result line)."""

    slot: int
    record: dict[str, Any]


@dataclass(frozen=True)
class Started:
    """A worker began the job it was given (the job's clock starts)."""

    slot: int


@dataclass(frozen=True)
class Died:
    """A worker died while it held a job."""

    slot: int
    reason: str


@dataclass(frozen=True)
class InitFailed:
    """A worker could not start (its planner could not be built).

    ``message`` is the error; ``detail`` a traceback for an unexpected exception (else empty).
    """

    slot: int
    message: str
    detail: str = ""


def describe_init_error(exc: BaseException) -> tuple[str, str]:
    """(message, traceback or "") of an exception raised while a worker starts."""
    message = f"{type(exc).__name__}: {exc}"
    return message, "" if isinstance(exc, TrajVlnError) else traceback.format_exc()


Event = Started | Done | Died | InitFailed


class Pool(Protocol):
    """What the scheduler needs from a backend: ``size`` slots of one job each."""

    size: int

    def submit(self, slot: int, job: Job, attempt: int) -> None:
        """Give the idle worker ``slot`` a job."""

    def wait(self, timeout: float) -> list[Event]:
        """Events that happened (possibly none within ``timeout`` seconds)."""

    def restart(self, slot: int) -> None:
        """Replace worker ``slot`` (dead, or hung: then it is killed) with a fresh one."""

    def close(self, *, terminate: bool = False) -> None:
        """Stop every worker (at once with ``terminate``)."""


@contextlib.contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the duration of the block (restored afterwards)."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, old in saved.items():
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old


def exit_reason(code: int | None) -> str:
    """Why a worker process with exit ``code`` (None: still running, unresponsive) is gone."""
    if code is None:
        return "the worker process stopped responding"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"the worker process was killed by {name}"
    return f"the worker process exited with code {code}"
