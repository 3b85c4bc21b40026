"""The planner server's call queue: bounded, robot calls first, evaluation clients in turn, batched.

One worker thread owns the planner; request handlers :meth:`PlannerQueue.submit` a
:class:`Call` and wait for its future. The worker takes, in order:

1. **robot** calls (:attr:`Priority.ROBOT`), first come first served;
2. **evaluation** calls (:attr:`Priority.EVAL`) round-robin over their clients (the token's name,
   or the client id): a client whose call was taken goes to the back of the round, so a worker
   pool of 64 cannot starve another client's 2.

With a planner that has the batch form (``stage1_batch(requests)`` / ``stage2_batch(requests)``
over session requests, see :mod:`traj_vln_mj.planners.base`), the worker then gathers more calls
of the same stage in the same order, up to ``max_batch``, waiting at most ``gather_s`` for them,
and answers them with one batch call (a robot's call is batched only with other robots' calls,
without waiting, so it never pays for a batch of evaluation calls). A planner without it is
answered one call at a time (a gathered batch answered call by call would only make a robot call
wait behind it).

Bounds: at most ``max_queued`` evaluation calls and, separately, ``max_robot_queued`` robot calls
wait (so an evaluation flood cannot lock a walking robot out); one more is refused with
:class:`QueueFullError` (the server's 503, with the seconds to retry after). :meth:`cancel` (the
client timed out or disconnected) removes a waiting call, or, for a running one, sets its cancel
event, handed to a :class:`~traj_vln_mj.planners.cancel.Cancellable` planner, so the planner stops
at its next step (a batch stops when every call of it is cancelled). :meth:`close` refuses new
calls, fails the waiting ones with :class:`ShuttingDownError` and waits for the running call.

Stage 1's cache across the wire: with a :class:`~traj_vln_mj.planners.session_cache.SessionCache`
and a planner with the :class:`~traj_vln_mj.planners.session_cache.KeepsStage1Cache` hook, the
worker keeps the cache each stage 1 left and hands it back before that call's stage 2.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Iterator
from concurrent.futures import Future, InvalidStateError
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any, NamedTuple

from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.planners import base
from traj_vln_mj.planners.cancel import Cancellable
from traj_vln_mj.planners.session_cache import KeepsStage1Cache, SessionCache


class Priority(IntEnum):
    """Which calls go first: a robot's before an evaluation's."""

    ROBOT = 0
    EVAL = 1


class Stage(StrEnum):
    """What a call asks of the planner."""

    RESET = "reset"
    STAGE1 = "stage1"
    STAGE2 = "stage2"


@dataclass(frozen=True, kw_only=True)
class QueueConfig:
    """Bounds of a :class:`PlannerQueue` (see the module doc). ``gather_s``: seconds the worker
    waits for more calls to batch once it has one (0: only those already waiting)."""

    max_queued: int = 64
    max_robot_queued: int = 8
    max_batch: int = 8
    gather_s: float = 0.005

    def __post_init__(self) -> None:
        if self.max_queued < 1 or self.max_robot_queued < 1 or self.max_batch < 1:
            raise ConfigError(
                f"queue bounds must be >= 1, got max_queued={self.max_queued}, "
                f"max_robot_queued={self.max_robot_queued}, max_batch={self.max_batch}"
            )
        if not 0 <= self.gather_s <= 1:
            raise ConfigError(f"gather window must be 0..1 s, got {self.gather_s:g} s")


class QueueFullError(TrajVlnError):
    """Too many calls of this priority are waiting; retry after ``retry_after_s`` seconds."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class ShuttingDownError(TrajVlnError):
    """The server is shutting down: the call was not (and will not be) run."""


class CallCancelledError(TrajVlnError):
    """The call was cancelled before it ran (its client timed out or went away)."""


class CallResult(NamedTuple):
    """A call's answer: ``text`` (None for a reset), the planner's ``seconds`` for the call (of
    the whole batch for a batch), the ``batch`` size, and ``waited_s`` in the queue."""

    text: str | None
    seconds: float
    batch: int
    waited_s: float


class QueueStats(NamedTuple):
    """The queue now: calls waiting (all, of robots), running; calls and batches run so far."""

    queued: int
    robot_queued: int
    running: int
    calls: int
    batches: int


@dataclass(eq=False)
class Call:
    """One planner call: ``payload`` is the instruction (reset) or the stage's request."""

    stage: Stage
    payload: Any
    session: str = ""
    client: str = "-"
    priority: Priority = Priority.EVAL
    future: Future = field(default_factory=Future)
    cancel: threading.Event = field(default_factory=threading.Event)
    enqueued: float = field(default_factory=time.monotonic)


@dataclass(frozen=True, kw_only=True)
class _SessionRequest:
    """Stands in for ``planners.base.SessionRequest`` where that is not defined (same fields)."""

    session: str
    call_index: int
    request: Any


def session_request(session: str, request: Any) -> Any:
    """The batch form's request: ``request`` of conversation ``session`` at its call index."""

    first = getattr(request, "stage1", request)
    cls = getattr(base, "SessionRequest", _SessionRequest)
    return cls(session=session, call_index=int(first.call_index), request=request)


def _settle(future: Future, result: CallResult) -> None:
    """Answer ``future`` unless it is already done (or was cancelled)."""
    with suppress(InvalidStateError):
        future.set_result(result)


def _fail(future: Future, exc: BaseException) -> None:
    """Fail ``future`` unless it is already done (or was cancelled)."""
    with suppress(InvalidStateError):
        future.set_exception(exc)


class PlannerQueue:
    """The queue in front of one planner (see the module doc); a daemon worker thread."""

    def __init__(
        self,
        planner: Any,
        config: QueueConfig | None = None,
        *,
        caches: SessionCache | None = None,
    ) -> None:
        self.planner = planner
        self.config = config or QueueConfig()
        self.caches = caches
        self._batch_form = callable(getattr(planner, "stage1_batch", None)) and callable(
            getattr(planner, "stage2_batch", None)
        )
        self._cancellable = isinstance(planner, Cancellable)
        self._keeps_cache = caches is not None and isinstance(planner, KeepsStage1Cache)
        self._cond = threading.Condition()
        self._robot: deque[Call] = deque()
        self._eval: OrderedDict[str, deque[Call]] = OrderedDict()
        self._eval_count = 0
        self._running: list[Call] = []
        self._batch_cancel = threading.Event()
        self._closing = False
        self._calls = self._batches = 0
        self._batch_s = 0.0  # moving average of a batch's seconds (for Retry-After)
        self._thread = threading.Thread(target=self._work, name="planner-queue", daemon=True)
        self._thread.start()

    @property
    def max_batch(self) -> int:
        """The largest batch the worker runs (1 for a planner without the batch form)."""
        return self.config.max_batch if self._batch_form else 1

    # -- handlers' side ---------------------------------------------------------------------
    def submit(self, call: Call) -> Future:
        """Queue ``call``; its future gets a :class:`CallResult` or the planner's exception.
        Raises :class:`QueueFullError` or :class:`ShuttingDownError` at once."""
        with self._cond:
            if self._closing:
                raise ShuttingDownError("the planner server is shutting down")
            robot = call.priority is Priority.ROBOT
            waiting = len(self._robot) if robot else self._eval_count
            bound = self.config.max_robot_queued if robot else self.config.max_queued
            if waiting >= bound:
                kind = "robot" if robot else "evaluation"
                raise QueueFullError(
                    f"the planner queue is full ({waiting} {kind} calls waiting, the most "
                    f"allowed); retry later",
                    self._retry_after(waiting),
                )
            call.enqueued = time.monotonic()
            if robot:
                self._robot.append(call)
            else:
                self._eval.setdefault(call.client, deque()).append(call)
                self._eval_count += 1
            self._cond.notify_all()
        return call.future

    def cancel(self, call: Call) -> None:
        """The client gave up on ``call``: drop it if waiting, else stop it at the planner's next
        step (a batch: once all of its calls are cancelled)."""
        with self._cond:
            call.cancel.set()
            if self._remove(call):
                _fail(call.future, CallCancelledError("cancelled before it ran"))
            elif call in self._running and all(c.cancel.is_set() for c in self._running):
                self._batch_cancel.set()

    def stats(self) -> QueueStats:
        """The queue now (cheap: one lock, no planner)."""
        with self._cond:
            return QueueStats(
                len(self._robot) + self._eval_count,
                len(self._robot),
                len(self._running),
                self._calls,
                self._batches,
            )

    def close(self, timeout_s: float | None = None) -> None:
        """Refuse new calls, fail the waiting ones (:class:`ShuttingDownError`), and wait (at
        most ``timeout_s``) for the running call to finish."""
        with self._cond:
            self._closing = True
            waiting = [*self._robot, *(c for calls in self._eval.values() for c in calls)]
            self._robot.clear()
            self._eval.clear()
            self._eval_count = 0
            for call in waiting:
                _fail(call.future, ShuttingDownError("the server is shutting down"))
            self._cond.notify_all()
        self._thread.join(timeout_s)

    # -- the worker -------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            with self._cond:
                while not self._closing and not (self._robot or self._eval_count):
                    self._cond.wait()
                if self._closing:
                    return
                batch = self._gather()
                self._running = batch
                self._batch_cancel = threading.Event()
            t0 = time.perf_counter()
            try:
                self._execute(batch)
            except Exception as exc:  # the worker must live on: the calls get the failure
                for call in batch:
                    _fail(call.future, exc)
            finally:
                seconds = time.perf_counter() - t0
                with self._cond:
                    self._running = []
                    self._calls += len(batch)
                    self._batches += 1
                    self._batch_s = (
                        seconds if self._batches == 1 else 0.8 * self._batch_s + (0.2 * seconds)
                    )

    def _gather(self) -> list[Call]:
        """The next call, and (batch form) more of its stage, waiting up to ``gather_s``. A
        robot's call is batched with robots' calls only and waits for none: it costs one call,
        not a batch of evaluation calls."""
        first = self._next(None)
        if first is None:  # not reached: the caller waited for a call under the lock
            return []
        batch = [first]
        if first.stage is Stage.RESET or self.max_batch == 1:
            return batch
        robots_only = first.priority is Priority.ROBOT
        deadline = time.monotonic() + (0.0 if robots_only else self.config.gather_s)
        while len(batch) < self.max_batch:
            more = self._next(first.stage, robots_only=robots_only)
            if more is not None:
                batch.append(more)
                continue
            left = deadline - time.monotonic()
            if left <= 0 or self._closing:
                break
            self._cond.wait(left)
        return batch

    def _next(self, stage: Stage | None, *, robots_only: bool = False) -> Call | None:
        """Remove and return the next waiting call (of ``stage`` if given): robots first, then
        (unless ``robots_only``) evaluation clients in turn."""
        for call in self._robot:
            if stage is None or call.stage is stage:
                self._robot.remove(call)
                return call
        if robots_only:
            return None
        for client, calls in self._eval.items():
            for call in calls:
                if stage is None or call.stage is stage:
                    calls.remove(call)
                    self._eval_count -= 1
                    if calls:
                        self._eval.move_to_end(client)  # its turn is used
                    else:
                        del self._eval[client]
                    return call
        return None

    def _remove(self, call: Call) -> bool:
        """Take a waiting ``call`` out of the queue; False if it is not waiting."""
        if call.priority is Priority.ROBOT:
            if call in self._robot:
                self._robot.remove(call)
                return True
            return False
        calls = self._eval.get(call.client)
        if calls is None or call not in calls:
            return False
        calls.remove(call)
        self._eval_count -= 1
        if not calls:
            del self._eval[call.client]
        return True

    def _retry_after(self, waiting: int) -> int:
        """Whole seconds until the queue has likely made room (at least 1)."""
        batches = waiting / max(1, self.max_batch)
        return max(1, math.ceil(batches * self._batch_s))

    # -- running calls ----------------------------------------------------------------------
    def _execute(self, batch: list[Call]) -> None:
        """Answer ``batch`` (one stage): a reset, one batch call, or call by call."""
        live = [c for c in batch if not c.cancel.is_set()]
        for call in batch:
            if call.cancel.is_set():
                _fail(call.future, CallCancelledError("cancelled before it ran"))
        if not live:
            return
        if live[0].stage is Stage.RESET:
            self._each(live, lambda c: self.planner.reset(c.payload))
            if self.caches is not None:
                self.caches.evict_session(live[0].session)
        elif self._batch_form:
            self._as_batch(live)
        else:
            fn = self.planner.stage1 if live[0].stage is Stage.STAGE1 else self.planner.stage2
            self._each(live, lambda c: self._cached(c.stage, [c], lambda: [fn(c.payload)])[0])

    def _each(self, calls: list[Call], answer: Any) -> None:
        """Answer ``calls`` one at a time (each with its own cancel event)."""
        for call in calls:
            if call.cancel.is_set():
                _fail(call.future, CallCancelledError("cancelled before it ran"))
                continue
            started = time.monotonic()
            try:
                with self._cancel_on(call.cancel):
                    t0 = time.perf_counter()
                    text = answer(call)
                    seconds = time.perf_counter() - t0
            except BaseException as exc:  # the handler answers it (500)
                _fail(call.future, exc)
                continue
            _settle(call.future, CallResult(text, seconds, 1, started - call.enqueued))

    def _as_batch(self, calls: list[Call]) -> None:
        """Answer ``calls`` (one stage) with one call of the planner's batch form."""
        stage = calls[0].stage
        fn = self.planner.stage1_batch if stage is Stage.STAGE1 else self.planner.stage2_batch
        requests = [session_request(c.session, c.payload) for c in calls]
        started = time.monotonic()
        try:
            with self._cancel_on(self._batch_cancel):
                t0 = time.perf_counter()
                texts = self._cached(stage, calls, lambda: list(fn(requests)))
                seconds = time.perf_counter() - t0
            if len(texts) != len(calls):
                raise TypeError(f"the batch form answered {len(texts)} texts for {len(calls)}")
        except BaseException as exc:
            for call in calls:
                _fail(call.future, exc)
            return
        for call, text in zip(calls, texts, strict=True):
            _settle(call.future, CallResult(text, seconds, len(calls), started - call.enqueued))

    def _cached(self, stage: Stage, calls: list[Call], run: Any) -> list[str]:
        """``run()`` with stage 1's caches handed over (:class:`KeepsStage1Cache`): given back
        before a stage 2, kept after a stage 1 (calls without a session take no part)."""
        if not self._keeps_cache:
            return run()
        caches, planner = self.caches, self.planner
        sessions = [c.session for c in calls if c.session]
        if stage is Stage.STAGE2:
            for call in calls:
                kept = call.session and caches.take(call.session, call.payload.stage1.call_index)
                if kept:
                    planner.put_stage1_cache(call.session, kept)
        try:
            return run()
        finally:  # whatever the planner still holds comes back to the bounded store (or goes)
            for session in sessions:
                kept = planner.pop_stage1_cache(session)
                if kept is not None and stage is Stage.STAGE1:
                    caches.put(session, kept)

    @contextmanager
    def _cancel_on(self, event: threading.Event) -> Iterator[None]:
        """``event`` as the planner's cancel event while it runs (a Cancellable planner)."""
        if not self._cancellable:
            yield
            return
        self.planner.cancel = event
        try:
            yield
        finally:
            self.planner.cancel = None


__all__ = [
    "Call",
    "CallCancelledError",
    "CallResult",
    "PlannerQueue",
    "Priority",
    "QueueConfig",
    "QueueFullError",
    "QueueStats",
    "ShuttingDownError",
    "Stage",
    "session_request",
]
