"""PNG encoding of images: the one encoder every writer of a PNG file or PNG bytes uses.

Images are numpy arrays: (H, W, 3) RGB or (H, W, 4) RGBA uint8 (``rgb=True``, the package's
convention; OpenCV's BGR / BGRA with ``rgb=False``), or (H, W) uint8 / uint16 single-channel
images (e.g. the 16-bit depth PNG of :func:`traj_vln_mj.extrinsics.frames_io.depth_to_png16`).
OpenCV (``cv2``) is imported when the first image is encoded, so the modules that import this one
(the planner wire, the server) do not load it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.atomic import atomic_write_bytes
from traj_vln_mj.errors import ImageError

_DTYPES = (np.uint8, np.uint16)


def encode_png(image: Any, *, rgb: bool = True, compression: int = 1) -> bytes:
    """PNG bytes of ``image`` (see the module doc for the layouts). ``compression``: zlib level
    0 (none, fastest) to 9 (smallest). Raises :class:`ImageError` for any other shape or dtype."""
    import cv2

    img = np.asarray(image)
    channels = 1 if img.ndim == 2 else (img.shape[2] if img.ndim == 3 else 0)
    if channels not in (1, 3, 4) or img.dtype not in _DTYPES or img.size == 0:
        raise ImageError(
            f"cannot encode a {img.shape} {img.dtype} image as PNG; valid: (H, W), (H, W, 3) "
            "or (H, W, 4) uint8 / uint16"
        )
    if not 0 <= compression <= 9:
        raise ImageError(f"PNG compression must be 0 to 9, got {compression}")
    if rgb and channels == 3:
        img = img[:, :, ::-1]
    elif rgb and channels == 4:
        img = img[:, :, [2, 1, 0, 3]]
    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    )
    if not ok:  # pragma: no cover - OpenCV encodes every layout checked above
        raise ImageError(f"OpenCV could not encode a {img.shape} {img.dtype} image as PNG")
    return buf.tobytes()


def atomic_write_png(
    path: str | Path, image: Any, *, rgb: bool = True, compression: int = 1
) -> Path:
    """``image`` as a PNG file at ``path``, written atomically (see :func:`encode_png`)."""
    return atomic_write_bytes(path, encode_png(image, rgb=rgb, compression=compression))


__all__ = ["atomic_write_png", "encode_png"]
