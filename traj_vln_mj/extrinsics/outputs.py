"""Atomic output files: each file is written to a temporary sibling and renamed into place.

Callers compute everything first and write last, so an error leaves no output at all; a write
that fails midway leaves no half-written file (the temporary is removed).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np

from traj_vln_mj.atomic import (  # noqa: F401  (re-exported for the extrinsics modules)
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    jsonable,
)
from traj_vln_mj.errors import CalibrationError


def encode_png(image: np.ndarray, *, rgb: bool = True) -> bytes:
    """PNG bytes of an (H, W, 3) RGB uint8 (converted to OpenCV's BGR) or an (H, W) uint8/uint16."""
    img = np.asarray(image)
    if img.ndim == 3 and rgb:
        img = np.ascontiguousarray(img[:, :, ::-1])
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise CalibrationError(f"cannot encode a {img.shape} {img.dtype} image as PNG")
    return buf.tobytes()


def atomic_write_png(path: str | Path, image: np.ndarray, *, rgb: bool = True) -> Path:
    """PNG, atomically (see :func:`encode_png`)."""
    return atomic_write_bytes(path, encode_png(image, rgb=rgb))


#: A file path key: ``str``, ``Path`` or both (a Mapping is invariant in its key type).
_PathKey = TypeVar("_PathKey", bound=str | Path)


def write_all(files: Mapping[_PathKey, bytes]) -> list[Path]:
    """Write several prepared files, each atomically; returns their paths."""
    return [atomic_write_bytes(p, data) for p, data in files.items()]
