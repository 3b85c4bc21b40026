"""Atomic output files and JSON conversion: the one implementation every writer uses.

A file is written to a temporary sibling (``.<name>.<random>.tmp``) and renamed into place with
``os.replace``, so a reader sees the old file or the whole new one, never half of it, and a write
that fails leaves nothing behind.

Modes follow the user's umask like any other tool's output (``0o666 & ~umask`` for files,
``0o777 & ~umask`` for folders: 0644 / 0755 under the usual 022), not the private 0600 / 0700 of
``tempfile.mkstemp`` / ``mkdtemp``: a run folder built in a :func:`temp_dir` and renamed into place
is as readable as any other folder the user makes.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np


def current_umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux ``/proc``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not thread-safe, but only a fallback)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Permission bits of a new file: ``0o666 & ~umask``."""
    return 0o666 & ~current_umask()


def dir_mode() -> int:
    """Permission bits of a new folder: ``0o777 & ~umask``."""
    return 0o777 & ~current_umask()


def temp_dir(parent: str | Path, prefix: str) -> Path:
    """A new empty folder ``parent/<prefix><random>`` (created with ``parent``) to fill and then
    rename into place, with the umask's folder mode (see the module doc)."""
    parent = Path(parent)
    parent.mkdir(parents=True, exist_ok=True)
    path = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    os.chmod(path, dir_mode())
    return path


def temp_sibling(path: str | Path) -> Path:
    """A new empty hidden file ``.<name>.<random>.tmp`` beside ``path`` (parent folders are
    created), with the umask's file mode, to be written and then :func:`commit` ted."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())
    finally:
        os.close(fd)
    return Path(tmp)


def commit(tmp: str | Path, path: str | Path) -> Path:
    """Move a finished temporary file or folder (:func:`temp_sibling`, :func:`temp_dir`, or a
    hidden partial file a library streamed into) onto ``path`` in one rename; returns ``path``."""
    os.replace(tmp, path)
    return Path(path)


def atomic_write_with(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Atomically write a file that ``write(tmp)`` produces by name (a library that saves to a
    path, e.g. a Rerun recording): the temporary is removed if ``write`` raises."""
    tmp = temp_sibling(path)
    try:
        write(tmp)
        return commit(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parent folders are created), mode per the umask."""

    def write(tmp: Path) -> None:
        tmp.write_bytes(data)

    return atomic_write_with(path, write)


def atomic_write_text(path: str | Path, text: str) -> Path:
    """UTF-8 text, atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(value: Any) -> Any:
    """Plain JSON types from dataclasses, mappings, sequences, numpy arrays and scalars, paths.

    Non-finite floats become ``None`` (JSON has no NaN or infinity).
    """
    if is_dataclass(value) and not isinstance(value, type):
        return jsonable(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def atomic_write_json(path: str | Path, data: Any, *, indent: int = 1, **dumps: Any) -> Path:
    """``data`` as JSON (see :func:`jsonable`), atomically."""
    text = json.dumps(jsonable(data), indent=indent, allow_nan=False, **dumps) + "\n"
    return atomic_write_text(path, text)
