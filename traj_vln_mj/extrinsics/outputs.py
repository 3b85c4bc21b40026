"""Atomic output files: each file is written to a temporary sibling and renamed into place.

Callers compute everything first and write last, so an error leaves no output at all; a write
that fails midway leaves no half-written file (the temporary is removed).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj_vln_mj.errors import CalibrationError


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """UTF-8 text, atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def jsonable(value: Any) -> Any:
    """numpy arrays / scalars and tuples to plain JSON types; non-finite floats to None."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def atomic_write_json(path: str | Path, data: Any) -> Path:
    """JSON (numpy arrays as lists, non-finite floats as null), atomically."""
    return atomic_write_text(path, json.dumps(jsonable(data), indent=2) + "\n")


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


def write_all(files: Mapping[str | Path, bytes]) -> list[Path]:
    """Write several prepared files, each atomically; returns their paths."""
    return [atomic_write_bytes(p, data) for p, data in files.items()]
