"""A pool's worker processes: the one shutdown both local pools share
(:class:`~traj_vln_mj.eval.runner.LocalPool`, :class:`~traj_vln_mj.eval.lockstep.LockstepPool`)
and the one loop their workers read the parent's messages with."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Sequence
from typing import Any

#: Seconds the processes get to finish after being asked (``terminate``: after SIGTERM).
STOP_GRACE_S = 30.0
TERMINATE_GRACE_S = 2.0


def parent_messages(conn: Any) -> Iterator[Any]:
    """The messages a worker process receives on its pipe ``conn``, until the parent sends
    ``None`` (stop) or is gone (the pipe breaks)."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if msg is None:
            return
        yield msg


def stop_processes(procs: Sequence[Any], conns: Sequence[Any], *, terminate: bool) -> None:
    """Ask every live process to stop (``None`` down its pipe), or terminate it; reap them all
    within the grace period (killing what is left) and close the pipes. ``procs`` may hold None
    for a slot without a process."""
    if not terminate:
        for proc, conn in zip(procs, conns, strict=True):
            if proc is not None:
                with contextlib.suppress(OSError):
                    conn.send(None)
    deadline = time.monotonic() + (TERMINATE_GRACE_S if terminate else STOP_GRACE_S)
    for proc in procs:
        if proc is None:
            continue
        if terminate:
            proc.terminate()
        proc.join(timeout=max(0.1, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5)
    for conn in conns:
        with contextlib.suppress(OSError):
            conn.close()
