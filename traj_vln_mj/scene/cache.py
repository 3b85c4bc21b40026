"""Content-hashed on-disk cache with atomic entries.

An entry is a directory ``<cache_root>/<namespace>/<key>/``. It is built in a temporary sibling
directory and moved into place with :func:`traj_vln_mj.atomic.commit`, so a crash while writing
never leaves a half-written entry: readers see either no entry or a complete one (marked by
``COMPLETE``).
The root is ``$TRAJ_VLN_MJ_CACHE`` or ``~/.cache/traj_vln_mj``.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path

from traj_vln_mj.atomic import atomic_write_text, commit, temp_dir

CACHE_ENV = "TRAJ_VLN_MJ_CACHE"
COMPLETE_MARK = "COMPLETE"


def cache_root(override: str | os.PathLike | None = None) -> Path:
    """The cache root: ``override``, else ``$TRAJ_VLN_MJ_CACHE``, else ``~/.cache/traj_vln_mj``."""
    if override is not None:
        return Path(override)
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    return Path.home() / ".cache" / "traj_vln_mj"


def hash_bytes(chunks: Iterable[bytes]) -> str:
    """SHA-256 hex digest (first 32 hex chars) of the concatenated byte chunks."""
    h = hashlib.sha256()
    for c in chunks:
        h.update(len(c).to_bytes(8, "little"))
        h.update(c)
    return h.hexdigest()[:32]


def hash_files(paths: Iterable[Path], extra: str = "") -> str:
    """Content hash of files (bytes streamed, in the given order) plus an ``extra`` string."""
    h = hashlib.sha256(extra.encode())
    for p in paths:
        h.update(b"\0file\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()[:32]


def lookup(root: Path, namespace: str, key: str) -> Path | None:
    """The complete entry directory for ``key``, or None if there is none."""
    entry = root / namespace / key
    if (entry / COMPLETE_MARK).is_file():
        return entry
    return None


def write_entry(root: Path, namespace: str, key: str, fill: Callable[[Path], None]) -> Path:
    """Create an entry atomically: ``fill(tmpdir)`` writes the files, then the dir is renamed.

    If ``fill`` raises, the temporary directory is removed; if the process dies, only a hidden
    ``.tmp-*`` directory may remain, which is never read as an entry. If another process won the
    race, the existing complete entry is kept.
    """
    ns = root / namespace
    ns.mkdir(parents=True, exist_ok=True)
    final = ns / key
    tmp = temp_dir(ns, prefix=f".tmp-{key}-")
    try:
        fill(tmp)
        atomic_write_text(tmp / COMPLETE_MARK, "ok\n")
        if final.exists() and not (final / COMPLETE_MARK).is_file():
            shutil.rmtree(final, ignore_errors=True)  # stale incomplete entry (pre-atomic writer)
        try:
            commit(tmp, final)
        except OSError:
            if lookup(root, namespace, key) is None:
                raise
            shutil.rmtree(tmp, ignore_errors=True)  # lost a race; the other entry is complete
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
