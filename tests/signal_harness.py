"""Deliver a signal to this very process at a chosen point of an entry point, deterministically.

``python tests/signal_harness.py --at POINT --signal SIGINT|SIGTERM [--nth N] MODULE [ARGS...]``
patches one call of the project and then runs ``MODULE.main(ARGS)``, exiting with its return
code. On the ``N``-th (default 1st) call of the patched function the process sends itself the
signal, once, from INSIDE the Python half of a ctypes call: the signal handler then runs in the
middle of ctypes' argument conversion, exactly where a terminal's Ctrl-C caught MuJoCo's EGL
context switch (``eglMakeCurrent``) and Python's default handler became
``ctypes.ArgumentError: argument 1: KeyboardInterrupt``.

Points:
- ``render``: :meth:`traj_vln_mj.sensors.RgbdSensors.render` (every off-screen render);
- ``write``: the run folder's JSON writes (``traj_vln_mj.recorder.atomic_write_json``: the
  first is ``episode.json``);
- ``video``: the encoding of the video's remaining frames when the episode's folder is written
  (:meth:`traj_vln_mj.recorder.RunRecorder.finish_video`);
- ``result``: an evaluation's result line (``traj_vln_mj.eval.results.ResultsFile.append``).
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import importlib
import os
import signal
import sys


class _KillWhileConverting:
    """A ctypes argument type whose conversion (Python code run by ctypes) sends the signal."""

    signum = signal.SIGINT

    @classmethod
    def from_param(cls, value: int) -> ctypes.c_int:
        os.kill(os.getpid(), cls.signum)  # the handler runs here, inside the foreign call
        return ctypes.c_int(int(value))


def _deliver(signum: int) -> None:
    _KillWhileConverting.signum = signum
    labs = ctypes.CDLL(None).labs
    labs.argtypes = [_KillWhileConverting]
    labs.restype = ctypes.c_long
    labs(1)


def _patch(owner: object, name: str, signum: int, nth: int) -> None:
    original = getattr(owner, name)
    calls = [0]

    @functools.wraps(original)
    def patched(*args, **kwargs):
        calls[0] += 1
        if calls[0] == nth:
            _deliver(signum)
        return original(*args, **kwargs)

    setattr(owner, name, patched)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="signal_harness")
    parser.add_argument("--at", choices=("render", "write", "video", "result"), required=True)
    parser.add_argument("--signal", choices=("SIGINT", "SIGTERM"), required=True)
    parser.add_argument("--nth", type=int, default=1)
    parser.add_argument("module")
    parser.add_argument("args", nargs=argparse.REMAINDER)
    opts = parser.parse_args(argv)
    signum = int(signal.Signals[opts.signal])
    if opts.at == "render":
        from traj_vln_mj.sensors import RgbdSensors

        _patch(RgbdSensors, "render", signum, opts.nth)
    elif opts.at == "write":
        import traj_vln_mj.recorder as recorder

        _patch(recorder, "atomic_write_json", signum, opts.nth)
    elif opts.at == "video":
        from traj_vln_mj.recorder import RunRecorder

        _patch(RunRecorder, "finish_video", signum, opts.nth)
    else:
        from traj_vln_mj.eval.results import ResultsFile

        _patch(ResultsFile, "append", signum, opts.nth)
    return int(importlib.import_module(opts.module).main(opts.args))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
