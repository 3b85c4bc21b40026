"""Stopping a pool's worker processes: the one shutdown both local pools share
(:class:`~traj_vln_mj.eval.runner.LocalPool`, :class:`~traj_vln_mj.eval.lockstep.LockstepPool`)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence
from typing import Any

#: Seconds the processes get to finish after being asked (``terminate``: after SIGTERM).
STOP_GRACE_S = 30.0
TERMINATE_GRACE_S = 2.0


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
