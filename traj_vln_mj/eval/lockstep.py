"""Episodes in lockstep: a worker runs N episodes at once and answers their planner calls together.

``eval --lockstep N``: each worker process runs N episode threads (slots), each with its own
world (its own MuJoCo data and GL contexts, made current in that thread by every render), and
one planner shared through a :class:`Batcher`. A slot's planner is a :class:`SlotPlanner`: its
``stage1`` / ``stage2`` hand the request to the batcher and block; once every episode in flight is
waiting (or has finished), the batcher answers them all with one ``stage1_batch`` and one
``stage2_batch`` call (:mod:`traj_vln_mj.planners.base`), from the thread that completed the set.
The episode loop is unchanged: it calls its planner and gets an answer, later.

Results are the sequential ones: every random source an episode draws from is its own world's
(reseeded from the job), the episode code is the same, and a batch answers each request as it
would alone (greedy decoding; up to float ties in a padded batch). A planner without a batch form
(the teacher, a remote planner) may keep per-episode state, so each slot gets its own instance
and the batcher calls it one request at a time.

:class:`LockstepPool` is the runner's local pool for it: ``workers * N`` slots in ``workers``
processes. A process that dies takes its N episodes with it; each is retried like any crashed
episode (and, with ``--episode-timeout``, an episode over it has its process killed, which retries
the other episodes of that process too).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import queue
import signal
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.jobs import Job
from traj_vln_mj.eval.pool import (
    Died,
    Done,
    InitFailed,
    Started,
    describe_init_error,
    environment,
    exit_reason,
)
from traj_vln_mj.eval.processes import parent_messages, stop_processes
from traj_vln_mj.eval.worker import EvalWorker, WorkerSettings, thread_env
from traj_vln_mj.planners.base import SessionRequest, batched, has_batch_form


@dataclass(frozen=True)
class BatchRecord:
    """One answered batch: its stage, its sessions in order, and its wall time (s)."""

    stage: int
    sessions: tuple[str, ...]
    seconds: float


class Batcher:
    """Gathers the planner calls of the episodes in flight and answers them together.

    Sessions :meth:`join` before their episode and :meth:`leave` after it; :meth:`ask` blocks
    until every joined session is waiting, then one thread answers the whole set: per planner, one
    ``stage1_batch`` of the stage-1 requests and one ``stage2_batch`` of the stage-2 ones.
    ``history`` lists the batches answered (:class:`BatchRecord`).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._live: set[str] = set()
        self._waiting: dict[str, tuple[int, Any, Any]] = {}
        self._answers: dict[str, tuple[bool, Any, float]] = {}
        self.history: list[BatchRecord] = []

    def join(self, session: str) -> None:
        """``session`` is in flight: batches wait for it."""
        with self._cond:
            if session in self._live:
                raise ConfigError(f"session {session!r} is already in flight")
            self._live.add(session)

    def leave(self, session: str) -> None:
        """``session`` has finished: batches no longer wait for it."""
        with self._cond:
            self._live.discard(session)
            self._waiting.pop(session, None)
            self._serve_if_ready()

    def ask(self, session: str, stage: int, request: Any, planner: Any) -> tuple[str, float]:
        """``(answer, seconds)``: ``planner``'s answer to ``request`` (stage 1 or 2), given with the
        other sessions' requests, and the wall time of the batch it was in. Re-raises the
        planner's exception."""
        with self._cond:
            if session not in self._live:
                raise ConfigError(f"session {session!r} asks without having joined")
            self._waiting[session] = (stage, request, planner)
            self._serve_if_ready()
            while session not in self._answers:
                self._cond.wait()
            ok, value, seconds = self._answers.pop(session)
        if not ok:
            raise value
        return value, seconds

    def _serve_if_ready(self) -> None:
        """With the lock held: answer the waiting requests if every live session waits."""
        if not self._waiting or set(self._waiting) != self._live:
            return
        waiting, self._waiting = self._waiting, {}
        groups: dict[tuple[int, int], list[tuple[str, Any, Any]]] = {}
        for session, (stage, request, planner) in waiting.items():
            groups.setdefault((stage, id(planner)), []).append((session, request, planner))
        t0 = time.perf_counter()
        results: dict[str, tuple[bool, Any]] = {}
        for (stage, _), items in sorted(groups.items(), key=lambda kv: kv[0][0]):
            results.update(_answer_group(stage, items))
        seconds = time.perf_counter() - t0
        for (stage, _), items in groups.items():
            self.history.append(BatchRecord(stage, tuple(s for s, _, _ in items), seconds))
        for session, (ok, value) in results.items():
            self._answers[session] = (ok, value, seconds)
        self._cond.notify_all()


def _answer_group(stage: int, items: list[tuple[str, Any, Any]]) -> dict[str, tuple[bool, Any]]:
    """One batch call of one planner for one stage: ``session -> (ok, answer or exception)``."""
    planner = batched(items[0][2])
    try:
        calls = [SessionRequest.of(session, request) for session, request, _ in items]
        answers = (planner.stage1_batch if stage == 1 else planner.stage2_batch)(calls)
        if len(answers) != len(calls):
            raise RuntimeError(f"the planner gave {len(answers)} answers to {len(calls)} requests")
    except Exception as exc:  # every episode of the batch records the planner's error
        return {session: (False, exc) for session, _, _ in items}
    return {session: (True, a) for (session, _, _), a in zip(items, answers, strict=True)}


class SlotPlanner:
    """A slot's planner: the shared (or the slot's own) planner, its calls through the batcher.

    ``session`` names the episode in flight. ``last_call["seconds"]`` is the wall time of the
    batch the latest call was in. Everything else is the planner's own.
    """

    def __init__(self, batcher: Batcher, planner: Any) -> None:
        self._batcher = batcher
        self._planner = planner
        self.session = ""
        self.last_call: dict[str, Any] = {}

    def __getattr__(self, name: str) -> Any:
        return getattr(self._planner, name)

    def reset(self, instruction: str) -> None:
        """The planner's reset (a shared planner with a batch form is stateless by contract)."""
        reset = getattr(self._planner, "reset", None)
        if callable(reset):
            reset(instruction)

    def stage1(self, request: Any) -> str:
        """Stage 1, answered in the next batch."""
        return self._ask(1, request)

    def stage2(self, request: Any) -> str:
        """Stage 2, answered in the next batch."""
        return self._ask(2, request)

    def _ask(self, stage: int, request: Any) -> str:
        text, seconds = self._batcher.ask(self.session, stage, request, self._planner)
        self.last_call = {"stage": stage, "seconds": seconds, "text": text}
        return text

    def close(self) -> None:
        """Nothing: the lockstep worker closes the planners."""


class LockstepWorker:
    """``size`` episode slots sharing one planner (or one each, without a batch form)."""

    def __init__(self, settings: WorkerSettings, size: int) -> None:
        if size < 1:
            raise ConfigError(f"--lockstep must be >= 1, got {size}")
        first = settings.make_planner()
        planners = [first] * size
        if not has_batch_form(first):
            planners = [first] + [settings.make_planner() for _ in range(size - 1)]
        self.planners = list({id(p): p for p in planners}.values())
        self.batcher = Batcher()
        self.slots = [EvalWorker(settings, planner=SlotPlanner(self.batcher, p)) for p in planners]

    def run_slot(self, slot: int, job: Job, attempt: int = 1) -> dict[str, Any]:
        """Run ``job`` in ``slot`` (call from that slot's own thread: its world lives there)."""
        worker = self.slots[slot]
        worker.planner.session = job.job_id
        self.batcher.join(job.job_id)
        try:
            return worker.run(job, attempt)
        finally:
            self.batcher.leave(job.job_id)

    def run_all(self, jobs: Sequence[Job]) -> list[dict[str, Any]]:
        """Every job, ``size`` at a time in lockstep (in-process; the records in job order)."""
        todo: queue.Queue[tuple[int, Job]] = queue.Queue()
        for item in enumerate(jobs):
            todo.put(item)
        records: dict[int, dict[str, Any]] = {}

        def slot_main(slot: int) -> None:
            try:
                while True:
                    try:
                        index, job = todo.get_nowait()
                    except queue.Empty:
                        return
                    records[index] = self.run_slot(slot, job)
            finally:
                self.slots[slot].close_world()

        threads = [
            threading.Thread(target=slot_main, args=(s,), name=f"lockstep-{s}", daemon=True)
            for s in range(len(self.slots))
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return [records[i] for i in range(len(jobs))]

    def close(self) -> None:
        """Close the slots' worlds (call from their threads first) and the planners."""
        try:
            for worker in self.slots:
                worker.close_world()
        finally:
            for planner in self.planners:
                close = getattr(planner, "close", None)
                if callable(close):
                    close()


# ----------------------------------------------------------------------------- the pool


def _lockstep_main(conn: Any, settings: WorkerSettings, size: int) -> None:
    """Body of a lockstep worker process: ``size`` slot threads fed through one pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        worker = LockstepWorker(settings, size)
    except Exception as exc:
        conn.send(("init_failed", 0, describe_init_error(exc)))
        return
    send_lock = threading.Lock()

    def send(message: tuple) -> None:
        with send_lock, contextlib.suppress(OSError):
            conn.send(message)

    inboxes: list[queue.Queue] = [queue.Queue() for _ in range(size)]

    def slot_main(slot: int) -> None:
        try:
            while True:
                item = inboxes[slot].get()
                if item is None:
                    return
                job, attempt = item
                send(("started", slot, None))
                send(("done", slot, worker.run_slot(slot, job, attempt)))
        finally:
            worker.slots[slot].close_world()  # its GL contexts are current in this thread

    threads = [
        threading.Thread(target=slot_main, args=(s,), name=f"lockstep-{s}", daemon=True)
        for s in range(size)
    ]
    for t in threads:
        t.start()
    try:
        for slot, job, attempt in parent_messages(conn):
            inboxes[slot].put((job, attempt))
    finally:
        for inbox in inboxes:
            inbox.put(None)
        for t in threads:
            t.join()
        worker.close()


class LockstepPool:
    """The runner's pool for ``--lockstep N``: ``processes * N`` slots, N per worker process.

    Same protocol as :class:`traj_vln_mj.eval.runner.LocalPool` (``submit`` / ``wait`` /
    ``restart`` / ``close``); slot ``s`` is episode slot ``s % N`` of process ``s // N``.
    """

    def __init__(self, processes: int, settings: WorkerSettings, lockstep: int) -> None:
        if processes < 1:
            raise ConfigError(f"--workers must be >= 1, got {processes}")
        if lockstep < 1:
            raise ConfigError(f"--lockstep must be >= 1, got {lockstep}")
        self.lockstep = lockstep
        self.processes = processes
        self.size = processes * lockstep
        self.settings = settings
        self._ctx = mp.get_context("spawn")
        self._procs: list[Any] = [None] * processes
        self._conns: list[Any] = [None] * processes
        self._busy = [False] * self.size
        self._orphans: list[Any] = []  # Died events owed to slots of a replaced process
        self._replaced: set[int] = set()  # slots told of a death whose process is already new
        self._told: set[int] = set()  # slots reported dead with their process, not restarted yet
        self._env = thread_env(processes)
        for proc in range(processes):
            self._start(proc)

    def _slots_of(self, proc: int) -> range:
        return range(proc * self.lockstep, (proc + 1) * self.lockstep)

    def _start(self, proc: int) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(
            target=_lockstep_main,
            args=(child, self.settings, self.lockstep),
            name=f"traj-vln-eval-lockstep-{proc}",
            daemon=True,
        )
        with environment(self._env):  # a spawned child copies os.environ when it starts
            process.start()
        child.close()
        self._procs[proc] = process
        self._conns[proc] = parent
        for slot in self._slots_of(proc):
            self._busy[slot] = False

    def submit(self, slot: int, job: Job, attempt: int) -> None:
        """Send a job to episode slot ``slot``."""
        self._busy[slot] = True
        with contextlib.suppress(OSError):
            self._conns[slot // self.lockstep].send((slot % self.lockstep, job, attempt))

    def wait(self, timeout: float) -> list[Any]:
        """Messages from the processes, and a Died event for every busy slot of a dead one."""
        from multiprocessing.connection import wait

        events: list[Any] = list(self._orphans)
        self._orphans.clear()
        watch: dict[Any, int] = {}
        for proc in range(self.processes):
            watch[self._conns[proc]] = proc
            watch[self._procs[proc].sentinel] = proc
        ready = wait(list(watch), timeout=0 if events else timeout)
        for proc in sorted({watch[obj] for obj in ready}):
            conn, base = self._conns[proc], proc * self.lockstep
            received = False
            try:
                while conn.poll():
                    tag, sub, payload = conn.recv()
                    received = True
                    if tag == "started":
                        events.append(Started(base + sub))
                    elif tag == "done":
                        self._busy[base + sub] = False
                        events.append(Done(base + sub, payload))
                    else:
                        events.append(InitFailed(base, *payload))
            except (EOFError, OSError):
                pass  # the process is gone; its sentinel tells
            if received:
                continue  # a death right after a message is reported by the next wait()
            process = self._procs[proc]
            if not process.is_alive():
                process.join(timeout=5)
                reason = exit_reason(process.exitcode)
                for slot in self._slots_of(proc):
                    if self._busy[slot]:
                        self._busy[slot] = False
                        self._told.add(slot)
                        events.append(Died(slot, reason))
        return events

    def restart(self, slot: int) -> None:
        """Replace the process of ``slot`` (killed first if it runs); its other busy slots are
        reported dead at the next :meth:`wait`, and their own restarts are then no-ops."""
        self._told.discard(slot)
        if slot in self._replaced:
            self._replaced.discard(slot)
            return
        proc = slot // self.lockstep
        process = self._procs[proc]
        if process.is_alive():
            process.kill()
        process.join(timeout=10)
        for other in self._slots_of(proc):
            if other == slot:
                continue
            if self._busy[other]:
                self._orphans.append(
                    Died(other, "another episode's restart replaced its lockstep worker process")
                )
                self._replaced.add(other)
            elif other in self._told:  # died with the process, told already: one restart
                self._told.discard(other)
                self._replaced.add(other)
        with contextlib.suppress(OSError):
            self._conns[proc].close()
        self._start(proc)

    def close(self, *, terminate: bool = False) -> None:
        """Ask the processes to stop (or terminate them) and reap them."""
        stop_processes(self._procs, self._conns, terminate=terminate)
