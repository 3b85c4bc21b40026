"""Signals as flags: SIGINT and SIGTERM end the work at its next safe point, with the record kept.

A signal handler that raises (Python's default ``KeyboardInterrupt`` for SIGINT) can fire inside
any bytecode, including the Python half of a ctypes call (MuJoCo's EGL context switch turns it
into ``ctypes.ArgumentError``) or the writing of the run folder (which is then dropped). So the
entry points (``run``, ``eval``, ``dataset``) install :func:`signal_flags`: its handler only
records the signal. The work calls :func:`checkpoint` at its safe points (between control steps,
renders, planner calls and episodes), which raises :class:`SignalInterrupt` (a
``KeyboardInterrupt``, so every existing interrupted path applies) once a signal was received;
code that must finish what it is doing (the run folder's writing) asks :func:`received` instead
and cuts what can be cut (the video, at its next frame).

A second signal interrupts at once: the handler raises :class:`SignalInterrupt` wherever the
program is. An episode loop still ends ``interrupted`` with its record kept; interrupted inside
the run folder's writing, the hidden temporary folder is removed and no run folder is left.

The exit code is ``128 + signal number`` (:func:`traj_vln_mj.outcomes.signal_exit_code`: SIGINT
130, SIGTERM 143), as shells report it. Without :func:`signal_flags` (the package used as a
library) nothing changes: :func:`checkpoint` is a no-op and SIGINT raises ``KeyboardInterrupt``
as usual.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import NoReturn

#: The signals the entry points treat as "stop now, keep the record".
HANDLED_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)


class SignalInterrupt(KeyboardInterrupt):
    """Raised at a safe point after SIGINT or SIGTERM (``signum``; ``name`` e.g. ``"SIGTERM"``)."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.name = signal_name(signum)
        super().__init__(self.name)


class _Flags:
    """The process's received signals while :func:`signal_flags` is installed."""

    def __init__(self) -> None:
        self.installed = 0
        self.received: list[int] = []
        self.event = threading.Event()

    def handler(self, signum: int, _frame: object) -> None:
        self.received.append(int(signum))
        self.event.set()
        if len(self.received) > 1:  # a second signal: at once
            raise SignalInterrupt(self.received[0])


_FLAGS = _Flags()


def signal_name(signum: int) -> str:
    """``"SIGINT"`` for 2, ``"SIGTERM"`` for 15 (``"signal N"`` for one without a name)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@contextlib.contextmanager
def signal_flags(signums: tuple[int, ...] = HANDLED_SIGNALS) -> Iterator[None]:
    """Within the block, ``signums`` only set the flag (the second one raises at once); the
    previous handlers come back after it. Only the main thread can install handlers; elsewhere
    the block changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in signums}
    if not _FLAGS.installed:
        _FLAGS.received.clear()
        _FLAGS.event.clear()
    _FLAGS.installed += 1
    for s in signums:
        signal.signal(s, _FLAGS.handler)
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)
        _FLAGS.installed -= 1


@contextlib.contextmanager
def default_signals(signums: tuple[int, ...] = HANDLED_SIGNALS) -> Iterator[None]:
    """Within the block the interpreter's own behaviour, whatever was installed before (the
    flags of :func:`exit_with`, say): SIGINT raises ``KeyboardInterrupt`` at once, SIGTERM ends
    the process. The previous handlers come back after it; off the main thread nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in signums}
    for s in signums:
        signal.signal(s, signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL)
    try:
        yield
    finally:
        for s, old in previous.items():
            signal.signal(s, old)


def exit_with(main: Callable[[], int]) -> NoReturn:
    """``sys.exit(main())`` for an entry point's ``__main__`` block, with the flags installed
    for the rest of the process: a signal before ``main`` installs its own is kept (its first
    safe point ends the work), and one after it returned (during the interpreter's shutdown)
    cannot raise a traceback over a finished run."""
    if not _FLAGS.installed:
        _FLAGS.received.clear()
    _FLAGS.installed += 1  # never taken back: the process ends here
    for s in HANDLED_SIGNALS:
        signal.signal(s, _FLAGS.handler)
    sys.exit(main())


def received() -> int | None:
    """The first signal received under :func:`signal_flags` (its number), or None."""
    return _FLAGS.received[0] if _FLAGS.installed and _FLAGS.received else None


def received_name() -> str | None:
    """:func:`received` as a name (``"SIGINT"``), or None: what ``episode.json`` records."""
    signum = received()
    return None if signum is None else signal_name(signum)


def checkpoint() -> None:
    """A safe point: raise :class:`SignalInterrupt` when a signal was received."""
    signum = received()
    if signum is not None:
        raise SignalInterrupt(signum)


class SignalEvent:
    """An ``Event``-like view of the flag (``is_set()``) for cooperative cancellation: a VLM
    planner given it stops decoding at its next step once a signal arrives."""

    def is_set(self) -> bool:
        return received() is not None

    def clear(self) -> None:
        """Nothing to clear: a received signal ends the work."""


__all__ = [
    "HANDLED_SIGNALS",
    "exit_with",
    "SignalEvent",
    "SignalInterrupt",
    "checkpoint",
    "default_signals",
    "received",
    "received_name",
    "signal_flags",
    "signal_name",
]
