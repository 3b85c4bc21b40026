"""Atomic output files: each file is written to a temporary sibling and renamed into place.

Callers compute everything first and write last, so an error leaves no output at all; a write
that fails midway leaves no half-written file (the temporary is removed).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from traj_vln_mj.atomic import (  # noqa: F401  (re-exported for the extrinsics modules)
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    jsonable,
)
from traj_vln_mj.image_io import atomic_write_png, encode_png  # noqa: F401  (re-exported)


def write_all(files: Mapping[str | Path, bytes]) -> list[Path]:
    """Write several prepared files, each atomically; returns their paths."""
    return [atomic_write_bytes(p, data) for p, data in files.items()]
