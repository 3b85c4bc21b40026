"""The results file: one JSON line per finished episode, appended atomically.

Each line is written with ONE ``os.write`` of the complete line (``O_APPEND``) under an exclusive
``flock`` and fsynced before the call returns, so a crash or Ctrl-C loses at most the episodes in
flight and never interleaves two lines. Reading tolerates a torn last line (a crash in the middle of
a write on a file system that allows it); :meth:`ResultsFile.repair` cuts such a tail off before
new lines are appended. When one key appears more than once (``--retry-failed``), the last line
wins.

A line (``schema`` 1)::

    {"schema": 1, "key": "plain_room/plain_0/w1", "split": "shipped", "scene": "plain_room",
     "episode_id": "plain_0", "waypoints_per_call": 1, "seed": 123, "status": "ok",
     "termination": "stop", "metrics": {"ne": ..., "sr": ...}, "error": null, "attempts": 1, ...}

``status`` is ``ok`` (metrics present), ``error`` (the episode raised; ``error`` and ``traceback``
say why) or ``crashed`` (the worker process died on it twice).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from traj_vln_mj.errors import ConfigError

SCHEMA = 1
RESULTS_NAME = "results.jsonl"
STATUSES = ("ok", "error", "crashed")


def _clean(value: Any) -> Any:
    """JSON-ready copy: NaN / inf -> None (strict JSON), numpy scalars -> Python."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def encode_line(record: dict[str, Any]) -> bytes:
    """One complete line (UTF-8, ending in a newline) for ``record``."""
    text = json.dumps(_clean(record), sort_keys=True, ensure_ascii=False, allow_nan=False)
    if "\n" in text:  # pragma: no cover - json.dumps escapes newlines inside strings
        raise ConfigError("a result record serialised to more than one line")
    return (text + "\n").encode("utf-8")


class ResultsFile:
    """Append-only JSONL of episode results (see the module doc)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def append(self, record: dict[str, Any]) -> None:
        """Append one record as one line: a single write under an exclusive lock, then fsync."""
        data = encode_line(record)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                written = os.write(fd, data)
                if written != len(data):
                    raise OSError(
                        f"short write to {self.path}: {written} of {len(data)} bytes (disk full?)"
                    )
                os.fsync(fd)
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def repair(self) -> int:
        """Cut a torn last line (no trailing newline) off; returns the number of bytes removed."""
        if not self.path.is_file():
            return 0
        fd = os.open(self.path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                size = os.fstat(fd).st_size
                if size == 0:
                    return 0
                os.lseek(fd, max(0, size - 1), os.SEEK_SET)
                if os.read(fd, 1) == b"\n":
                    return 0
                # find the last newline, reading backwards in blocks
                pos = size
                keep = 0
                while pos > 0:
                    start = max(0, pos - 65536)
                    os.lseek(fd, start, os.SEEK_SET)
                    block = os.read(fd, pos - start)
                    idx = block.rfind(b"\n")
                    if idx >= 0:
                        keep = start + idx + 1
                        break
                    pos = start
                os.ftruncate(fd, keep)
                os.fsync(fd)
                return size - keep
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def iter_records(self) -> Iterator[dict[str, Any]]:
        """Every complete, valid line in file order; a torn or corrupt line is skipped (warned)."""
        if not self.path.is_file():
            return
        raw = self.path.read_bytes()
        lines = raw.split(b"\n")
        torn_tail = not raw.endswith(b"\n") and lines[-1] != b""
        body = lines[:-1]  # the part after the last newline is a torn line or empty
        for number, line in enumerate(body, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                warnings.warn(f"{self.path}:{number}: skipping a corrupt result line", stacklevel=2)
                continue
            if isinstance(rec, dict) and "key" in rec:
                yield rec
        if torn_tail:
            try:
                rec = json.loads(lines[-1])
            except (json.JSONDecodeError, UnicodeDecodeError):
                return  # a torn last line: the episode it held was in flight
            if isinstance(rec, dict) and "key" in rec:
                yield rec

    def latest(self) -> dict[str, dict[str, Any]]:
        """The last record of every key (``--retry-failed`` appends a newer line)."""
        out: dict[str, dict[str, Any]] = {}
        for rec in self.iter_records():
            out[str(rec["key"])] = rec
        return out


def read_results(path: str | Path) -> list[dict[str, Any]]:
    """The latest record per key of a results file or of an eval ``--out`` folder."""
    p = Path(path)
    if p.is_dir():
        p = p / RESULTS_NAME
    if not p.is_file():
        raise ConfigError(f"no results at {p}; give an eval --out folder or its {RESULTS_NAME}")
    return list(ResultsFile(p).latest().values())
