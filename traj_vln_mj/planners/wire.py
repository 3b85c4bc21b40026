"""The one wire format of the planner server and its client: pydantic models and the image codec.

Used by both ``python -m traj_vln_mj.serve`` (:mod:`traj_vln_mj.serve`, which validates request
bodies with these models) and :class:`traj_vln_mj.planners.remote.RemotePlanner` (which builds its
bodies and reads the answers with them), so the two cannot drift apart. Images travel as base64
PNG (lossless) or JPEG text of RGB uint8 (H, W, 3) arrays. ``privileged`` is never sent.

Endpoints: ``GET /health`` -> :class:`Health`; ``GET /whoami`` -> :class:`WhoAmI`; ``POST /reset``
:class:`ResetBody` -> :class:`ResetAnswer`; ``POST /stage1`` :class:`Stage1Body` -> :class:`Answer`;
``POST /stage2`` :class:`Stage2Body` -> :class:`Answer`; any error -> :class:`ErrorBody` with its
HTTP status.

Headers a client may send (:data:`ROLE_HEADER`, :data:`SESSION_HEADER`, :data:`CLIENT_HEADER`,
:data:`REQUEST_ID_HEADER`): its role (``robot`` or ``eval``: a robot's calls go first, honoured
only on a server without tokens, where a token named ``robot-...`` decides instead), its
conversation (stage 1's cache is kept for the same session's stage 2), its client id (evaluation
clients share the planner in turn by token name, else by this id, else by address) and a request
id (the server makes one if none is sent, and answers it in every response).
"""

from __future__ import annotations

import base64
import binascii
import io
import re
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from traj_vln_mj.errors import ImageError, TrajVlnError
from traj_vln_mj.image_io import encode_png
from traj_vln_mj.planners.base import ImageConfig, Stage1Request, Stage2Request

#: Most history images one stage-1 body may carry.
MAX_HISTORY = 256
ImageFormat = Literal["png", "jpeg"]
#: A client's role: a robot's calls go ahead of an evaluation's.
Role = Literal["robot", "eval"]
ROLES: tuple[Role, ...] = ("robot", "eval")
ROLE_HEADER = "X-TrajVLN-Role"
SESSION_HEADER = "X-TrajVLN-Session"
CLIENT_HEADER = "X-TrajVLN-Client"
REQUEST_ID_HEADER = "X-Request-Id"
#: A session id, client id or request id in a header: 1-128 of these characters.
HEADER_ID = re.compile(r"[A-Za-z0-9_.:@-]{1,128}")
HEADER_ID_RULE = "1-128 characters of A-Z a-z 0-9 _ . : @ -"


class BadImageError(TrajVlnError, ValueError):
    """An image field could not be decoded (the message names the field)."""


class _Model(BaseModel):
    # unknown fields are ignored, so a newer peer's additions do not break an older one
    model_config = ConfigDict(extra="ignore", frozen=True)


class QueueHealth(_Model):
    """The server's queue in ``GET /health``: calls waiting (all; of robots), running, calls and
    batches answered since the start, the most evaluation calls that may wait, the largest batch."""

    queued: int = 0
    robot_queued: int = 0
    running: int = 0
    calls: int = 0
    batches: int = 0
    max_queued: int = 0
    max_batch: int = 1


class Health(_Model):
    """``GET /health``: the served planner's name, image sizes and coordinate scale, its queue and
    the server's uptime (seconds; older servers send neither)."""

    status: Literal["ok"] = "ok"
    planner: str
    images: ImageConfig  # validated field by field, so new ImageConfig fields travel as well
    coord_scale: float
    queue: QueueHealth | None = None
    uptime_s: float | None = None


class WhoAmI(_Model):
    """``GET /whoami``: the name of the token the request carried (None: the server takes none).

    With tokens configured it needs a valid token like every endpoint but ``/health``, so a
    client checks its token with it when it is built."""

    client: str | None
    token_required: bool


class ResetBody(_Model):
    """``POST /reset``: start an episode."""

    instruction: str = ""


class ResetAnswer(_Model):
    """Answer of ``/reset``."""

    status: Literal["ok"] = "ok"


class Stage1Body(_Model):
    """``POST /stage1``: the first turn (images base64)."""

    instruction: str
    history: list[str] = Field(default_factory=list, max_length=MAX_HISTORY)
    current: str
    call_index: int = 0


class Stage2Body(_Model):
    """``POST /stage2``: stage 1, its answer and the down-looking view."""

    stage1: Stage1Body
    stage1_answer: str
    down: str


class Answer(_Model):
    """A stage's answer: the planner's raw text and the seconds the planner took."""

    text: str
    seconds: float


class ErrorBody(_Model):
    """Every error status (400, 401, 404, 409, 413, 422, 500, 503, 504) carries one of these."""

    error: str


# --- images ------------------------------------------------------------------------------------


def encode_image(image: np.ndarray, fmt: ImageFormat = "png", quality: int = 95) -> str:
    """An RGB uint8 (H, W, 3) array as base64 PNG or JPEG text."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ImageError(f"image must be an RGB uint8 (H, W, 3) array, got {arr.dtype} {arr.shape}")
    buf = io.BytesIO()
    if fmt == "png":
        data = encode_png(arr, compression=1)
    elif fmt == "jpeg":
        Image.fromarray(arr, mode="RGB").save(buf, format="JPEG", quality=quality)
        data = buf.getvalue()
    else:
        raise ImageError(f"image format {fmt!r} is not supported; valid: png, jpeg")
    return base64.b64encode(data).decode("ascii")


def decode_image(text: str, field: str) -> np.ndarray:
    """Base64 PNG/JPEG text -> RGB uint8 (H, W, 3); :class:`BadImageError` naming the field."""
    from PIL import Image, UnidentifiedImageError

    if not isinstance(text, str) or not text:
        raise BadImageError(f"{field}: expected base64 PNG or JPEG text")
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise BadImageError(f"{field}: not valid base64 ({exc})") from exc
    try:
        with Image.open(io.BytesIO(raw)) as img:
            if img.format not in ("PNG", "JPEG"):
                raise BadImageError(f"{field}: image format {img.format} is not PNG or JPEG")
            return np.asarray(img.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError) as exc:
        raise BadImageError(f"{field}: not a PNG or JPEG image ({exc})") from exc


# --- requests <-> bodies -------------------------------------------------------------------------


def stage1_body(request: Stage1Request, fmt: ImageFormat = "png", quality: int = 95) -> Stage1Body:
    """The wire body of a stage-1 request (``privileged`` left out)."""
    return Stage1Body(
        instruction=request.instruction,
        history=[encode_image(h, fmt, quality) for h in request.history],
        current=encode_image(request.current, fmt, quality),
        call_index=int(request.call_index),
    )


def stage2_body(request: Stage2Request, fmt: ImageFormat = "png", quality: int = 95) -> Stage2Body:
    """The wire body of a stage-2 request (``privileged`` left out)."""
    return Stage2Body(
        stage1=stage1_body(request.stage1, fmt, quality),
        stage1_answer=request.stage1_answer,
        down=encode_image(request.down, fmt, quality),
    )


def stage1_request(body: Stage1Body) -> Stage1Request:
    """A stage-1 request from its body (:class:`BadImageError` for an undecodable image)."""
    return Stage1Request(
        instruction=body.instruction,
        history=tuple(decode_image(h, f"history[{i}]") for i, h in enumerate(body.history)),
        current=decode_image(body.current, "current"),
        call_index=body.call_index,
    )


def stage2_request(body: Stage2Body) -> Stage2Request:
    """A stage-2 request from its body (image fields are named ``stage1.current``, ``down``)."""
    try:
        stage1 = stage1_request(body.stage1)
    except BadImageError as exc:
        raise BadImageError(f"stage1.{exc}") from exc
    return Stage2Request(
        stage1=stage1, stage1_answer=body.stage1_answer, down=decode_image(body.down, "down")
    )


__all__ = [
    "CLIENT_HEADER",
    "HEADER_ID",
    "HEADER_ID_RULE",
    "MAX_HISTORY",
    "REQUEST_ID_HEADER",
    "ROLES",
    "ROLE_HEADER",
    "SESSION_HEADER",
    "Answer",
    "BadImageError",
    "ErrorBody",
    "Health",
    "QueueHealth",
    "ResetAnswer",
    "Role",
    "ResetBody",
    "Stage1Body",
    "Stage2Body",
    "WhoAmI",
    "decode_image",
    "encode_image",
    "stage1_body",
    "stage1_request",
    "stage2_body",
    "stage2_request",
]
