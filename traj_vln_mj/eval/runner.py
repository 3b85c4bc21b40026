"""Run a job list on a pool of workers, appending one result line per finished episode.

:func:`evaluate` is the whole evaluation of one ``--out`` folder: lock the folder, check that the
stored run settings match, skip the jobs already finished (resume), run the rest on a pool, write
each result as it arrives. Pools: :class:`LocalPool` (worker processes, ``spawn`` context, one
planner and one world each) and :class:`traj_vln_mj.eval.ray_backend.RayPool` (Ray actors, same
worker code). The scheduler keeps one job in flight per worker and gives a worker jobs of the
scene it already has loaded when there are any.

Failures: an episode that raises is recorded (``status`` ``error``) by the worker itself; a
worker PROCESS that dies (segfault, ``os._exit``, out of memory) is replaced and its episode run
once more; dying again records it as ``crashed``. Neither stops the run.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import multiprocessing as mp
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.errors import ConfigError, PlannerError
from traj_vln_mj.eval.jobs import Job
from traj_vln_mj.eval.lockstep import LockstepPool
from traj_vln_mj.eval.pool import (
    Died,
    Done,
    Event,
    InitFailed,
    Pool,
    Started,
    describe_init_error,
    environment,
    exit_reason,
)
from traj_vln_mj.eval.processes import parent_messages, stop_processes
from traj_vln_mj.eval.progress import Progress
from traj_vln_mj.eval.ray_backend import RayPool
from traj_vln_mj.eval.results import RESULTS_NAME, ResultsFile
from traj_vln_mj.eval.worker import EvalWorker, WorkerSettings, crashed_record, thread_env
from traj_vln_mj.interrupts import checkpoint

#: Attempts per job when its worker process dies (the first try + one retry).
MAX_ATTEMPTS = 2
MANIFEST_NAME = "run.json"
LOCK_NAME = ".lock"


# ----------------------------------------------------------------------------- local processes


def _worker_main(conn: Any, settings: WorkerSettings) -> None:
    """Body of a local worker process: build the planner, then run jobs until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    try:
        worker = EvalWorker(settings)
    except Exception as exc:
        conn.send(("init_failed", describe_init_error(exc)))
        return
    try:
        for job, attempt in parent_messages(conn):
            conn.send(("started", None))
            conn.send(("done", worker.run(job, attempt)))
    finally:
        worker.close()


class LocalPool:
    """``size`` worker processes of the ``spawn`` context, one pipe each."""

    def __init__(self, size: int, settings: WorkerSettings) -> None:
        if size < 1:
            raise ConfigError(f"--workers must be >= 1, got {size}")
        self.size = size
        self.settings = settings
        self._ctx = mp.get_context("spawn")
        self._procs: list[Any] = [None] * size
        self._conns: list[Any] = [None] * size
        self._busy = [False] * size
        self._env = thread_env(size)
        for slot in range(size):
            self._start(slot)

    def _start(self, slot: int) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_worker_main,
            args=(child, self.settings),
            name=f"traj-vln-eval-{slot}",
            daemon=True,
        )
        with environment(self._env):  # a spawned child copies os.environ when it starts
            proc.start()
        child.close()
        self._procs[slot] = proc
        self._conns[slot] = parent
        self._busy[slot] = False

    def submit(self, slot: int, job: Job, attempt: int) -> None:
        """Send a job to worker ``slot``."""
        self._busy[slot] = True
        # a dead worker cannot take it; wait() reports the death through its sentinel
        with contextlib.suppress(OSError):
            self._conns[slot].send((job, attempt))

    def wait(self, timeout: float) -> list[Event]:
        """Messages from workers and deaths of busy workers."""
        from multiprocessing.connection import wait

        watch: dict[Any, tuple[str, int]] = {}
        for slot in range(self.size):
            watch[self._conns[slot]] = ("conn", slot)
            watch[self._procs[slot].sentinel] = ("proc", slot)
        ready = wait(list(watch), timeout=timeout)
        events: list[Event] = []
        handled: set[int] = set()
        for obj in ready:
            kind, slot = watch[obj]
            if slot in handled:
                continue
            handled.add(slot)
            conn = self._conns[slot]
            received = False
            try:
                while conn.poll():
                    tag, payload = conn.recv()
                    received = True
                    if tag == "started":
                        events.append(Started(slot))
                    elif tag == "done":
                        self._busy[slot] = False
                        events.append(Done(slot, payload))
                    else:
                        events.append(InitFailed(slot, *payload))
            except (EOFError, OSError):
                pass  # the worker is gone; its sentinel tells
            if received:
                continue  # a death right after a message is reported by the next wait()
            proc = self._procs[slot]
            if kind == "proc" or not proc.is_alive():
                proc.join(timeout=5)
                events.append(Died(slot, exit_reason(proc.exitcode)))
        return events

    def restart(self, slot: int) -> None:
        """Start a fresh process in place of the old one (killed first if it still runs)."""
        proc = self._procs[slot]
        if proc.is_alive():
            proc.kill()
        proc.join(timeout=10)
        with contextlib.suppress(OSError):
            self._conns[slot].close()
        self._start(slot)

    def close(self, *, terminate: bool = False) -> None:
        """Ask the workers to stop (or terminate them) and reap them."""
        stop_processes(self._procs, self._conns, terminate=terminate)


# ----------------------------------------------------------------------------- scheduling


class _Queue:
    """Pending (job, attempt) pairs grouped by scene, in job order within a scene."""

    def __init__(self, jobs: Sequence[Job]) -> None:
        self.by_scene: dict[str, deque[tuple[Job, int]]] = {}
        for job in jobs:
            self.by_scene.setdefault(job.scene_source, deque()).append((job, 1))

    def __bool__(self) -> bool:
        return any(self.by_scene.values())

    def push_front(self, job: Job, attempt: int) -> None:
        self.by_scene.setdefault(job.scene_source, deque()).appendleft((job, attempt))

    def pop_for(self, scene: str | None, busy_scenes: list[str]) -> tuple[Job, int]:
        """The next job for a worker holding ``scene`` (its own scene first)."""
        if scene is not None and self.by_scene.get(scene):
            return self.by_scene[scene].popleft()
        # the scene with the most pending jobs per worker already on it
        best = max(
            (s for s, q in self.by_scene.items() if q),
            key=lambda s: len(self.by_scene[s]) / (1 + busy_scenes.count(s)),
        )
        return self.by_scene[best].popleft()


def run_jobs(
    jobs: Sequence[Job],
    pool: Pool,
    sink: Callable[[dict[str, Any]], None],
    *,
    timeout: float | None = None,
) -> None:
    """Run every job on ``pool``; ``sink`` receives each final record (never raises for one).

    ``timeout``: seconds a job may take, from when its worker starts it (a worker that reports no
    start, e.g. a Ray actor, from when it is handed over); the first job of a scene in a worker
    also pays for loading the scene. A job over it has its worker killed and counts as a crash
    (retried once).
    """
    queue = _Queue(jobs)
    in_flight: dict[int, tuple[Job, int]] = {}
    started: dict[int, float] = {}
    slot_scene: dict[int, str | None] = dict.fromkeys(range(pool.size))
    while queue or in_flight:
        checkpoint()  # a signal (SIGINT, SIGTERM) stops the scheduler here: finished ones are kept
        for slot in range(pool.size):
            if slot in in_flight or not queue:
                continue
            busy = [slot_scene[s] for s in in_flight if slot_scene[s] is not None]
            job, attempt = queue.pop_for(slot_scene[slot], busy)
            pool.submit(slot, job, attempt)
            in_flight[slot] = (job, attempt)
            started[slot] = time.monotonic()
            slot_scene[slot] = job.scene_source
        events = pool.wait(0.5)
        for event in events:
            if isinstance(event, Started) and event.slot in in_flight:
                started[event.slot] = time.monotonic()
        events = [e for e in events if not isinstance(e, Started)]
        if timeout is not None:
            now = time.monotonic()
            late = {e.slot for e in events}
            events += [
                Died(
                    slot,
                    f"the episode ran over --episode-timeout {timeout:g} s and its "
                    "worker was killed",
                )
                for slot in in_flight
                if slot not in late and now - started[slot] > timeout
            ]
        for event in events:
            if isinstance(event, InitFailed):
                detail = f"\n{event.detail}" if event.detail else ""
                raise PlannerError(f"a worker could not build the planner: {event.message}{detail}")
            if event.slot not in in_flight:
                if isinstance(event, Died):  # an idle worker died: replace it quietly
                    pool.restart(event.slot)
                    slot_scene[event.slot] = None
                continue
            job, attempt = in_flight.pop(event.slot)
            if isinstance(event, Done):
                sink(event.record)
                continue
            pool.restart(event.slot)
            slot_scene[event.slot] = None
            if attempt < MAX_ATTEMPTS:
                queue.push_front(job, attempt + 1)
            else:
                sink(crashed_record(job, attempt, f"{event.reason} on each of {attempt} attempts"))


# ----------------------------------------------------------------------------- the evaluation


@dataclass(frozen=True)
class EvalOutcome:
    """What :func:`evaluate` did: records of the requested jobs (latest per key)."""

    out: Path
    ran: int
    skipped: int
    records: list[dict[str, Any]]


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``out`` (two evaluations must not share a folder)."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(
                f"another evaluation is writing to {out}; wait for it or give another --out"
            ) from None
        yield
    finally:
        os.close(fd)


def check_manifest(out: Path, identity: dict[str, Any], *, has_results: bool = True) -> bool:
    """Refuse to mix results of different settings; True when ``out`` holds a matching manifest.

    Only a run that produced results locks its folder: a manifest beside no results (a run that
    failed at start, e.g. a typo'd ``--planner``) is ignored and replaced by
    :func:`write_manifest` when the first result arrives.
    """
    path = out / MANIFEST_NAME
    if path.is_file() and has_results:
        try:
            stored = json.loads(path.read_text()).get("identity", {})
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path} is not valid JSON ({exc}); remove it to start over") from exc
        diff = {k: (stored.get(k), v) for k, v in identity.items() if stored.get(k) != v}
        if diff:
            lines = ", ".join(f"{k}: stored {a!r}, now {b!r}" for k, (a, b) in sorted(diff.items()))
            raise ConfigError(
                f"{out} holds results of other settings ({lines}); resume with the same settings "
                "or give another --out"
            )
        return True
    return False


def write_manifest(out: Path, identity: dict[str, Any]) -> Path:
    """Store the settings results depend on (``run.json``), before the first result line."""
    return atomic_write_json(
        out / MANIFEST_NAME, {"identity": identity, "created": time.time()}, sort_keys=True
    )


def evaluate(
    jobs: Sequence[Job],
    settings: WorkerSettings,
    out: str | Path,
    *,
    workers: int = 1,
    ray: str | None = None,
    identity: dict[str, Any] | None = None,
    limit: int | None = None,
    retry_failed: bool = False,
    progress: bool = True,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    episode_timeout: float | None = None,
) -> EvalOutcome:
    """Evaluate ``jobs`` into ``out`` (``results.jsonl``), resuming what a previous run finished.

    A job is skipped when ``out`` holds a line with its key (with ``retry_failed`` only a line with
    status ``ok`` counts). ``limit`` runs at most that many of the remaining jobs. ``on_result`` is
    called after each line is on disk. ``ray`` is a Ray address or ``"local"``.
    ``episode_timeout``: see :func:`run_jobs`.
    """
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if settings.lockstep < 1:
        raise ConfigError(f"--lockstep must be >= 1, got {settings.lockstep}")
    if settings.lockstep > 1 and ray is not None:
        raise ConfigError("--lockstep runs in local worker processes; with --ray give --lockstep 1")
    if episode_timeout is not None and episode_timeout <= 0:
        raise ConfigError(f"--episode-timeout must be > 0 seconds, got {episode_timeout}")
    if limit is not None and limit < 0:
        raise ConfigError(f"--limit must be >= 0, got {limit}")
    out = Path(out)
    with folder_lock(out):
        identity = identity or {"planner": settings.planner}
        results = ResultsFile(out / RESULTS_NAME)
        results.repair()
        latest = results.latest()
        manifest = check_manifest(out, identity, has_results=bool(latest))

        def finished(job: Job) -> bool:
            rec = latest.get(job.job_id)
            return rec is not None and (not retry_failed or rec.get("status") == "ok")

        pending = [j for j in jobs if not finished(j)]
        skipped = len(jobs) - len(pending)
        if limit is not None:
            pending = pending[:limit]
        bar = Progress(
            total=len(jobs), done=[latest[j.job_id] for j in jobs if finished(j)], enabled=progress
        )
        ran = 0

        def sink(record: dict[str, Any]) -> None:
            nonlocal ran, manifest
            if not manifest:  # the first result locks the folder to these settings
                write_manifest(out, identity)
                manifest = True
            results.append(record)
            latest[record["key"]] = record
            ran += 1
            bar.update(record)
            if on_result is not None:
                on_result(record)

        try:
            if pending:
                size = min(workers, len(pending))
                if ray is not None:
                    pool: Any = RayPool(size, settings, address=ray)
                elif settings.lockstep > 1:
                    n = -(-len(pending) // settings.lockstep)  # processes the jobs can fill
                    pool = LockstepPool(min(workers, n), settings, settings.lockstep)
                else:
                    pool = LocalPool(size, settings)
                try:
                    run_jobs(pending, pool, sink, timeout=episode_timeout)
                except BaseException:
                    pool.close(terminate=True)
                    raise
                pool.close()
        finally:
            bar.close()
        records = [latest[j.job_id] for j in jobs if j.job_id in latest]
    return EvalOutcome(out=out, ran=ran, skipped=skipped, records=records)
