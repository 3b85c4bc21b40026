"""A planner behind HTTP: ``python -m traj_vln_mj.serve --planner SPEC``.

Serves any planner spec the registry knows (a checkpoint directory, a policy card, ``teacher``...)
with FastAPI + uvicorn, so the simulator or the robot sends images and gets the planner's text;
``--planner http://HOST:PORT`` (:class:`traj_vln_mj.planners.remote.RemotePlanner`) is the client.

Options: ``--host`` (default ``127.0.0.1``: loopback only unless told), ``--port`` (8765),
``--max-request-mb`` (32: larger bodies get 413), ``--timeout-s`` (120: a call running longer gets
504), ``--option KEY=VALUE`` (planner options, e.g. ``device=cpu``).

Endpoints (JSON; images are base64 PNG or JPEG of RGB uint8 arrays):

- ``GET /health`` -> ``{"status", "planner", "images": {history_count, history_size, current_size,
  down_size, patch_multiple}, "coord_scale"}``
- ``POST /reset`` ``{"instruction"}`` -> ``{"status": "ok"}``
- ``POST /stage1`` ``{"instruction", "history": [img...], "current": img, "call_index"}`` ->
  ``{"text", "seconds"}``
- ``POST /stage2`` ``{"stage1": <stage1 body>, "stage1_answer", "down": img}`` ->
  ``{"text", "seconds"}``

Errors are JSON ``{"error": reason}``: 400 undecodable images / invalid values, 413 too large,
422 malformed JSON or missing fields, 500 the planner failed, 504 timed out. ``privileged`` is
never sent over HTTP (a planner that needs it, like the teacher, answers 500 with its reason).
"""

# No `from __future__ import annotations`: FastAPI must resolve the request models, which are
# defined inside create_app (so that fastapi/pydantic are imported only when serving).
import argparse
import asyncio
import base64
import binascii
import io
import sys
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from traj_vln_mj.errors import ConfigError, TrajVlnError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


class BadImageError(ValueError):
    """An image field could not be decoded."""


def encode_image(image: np.ndarray, fmt: str = "png", quality: int = 95) -> str:
    """An RGB uint8 array as base64 PNG or JPEG text."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"image must be an RGB uint8 (H, W, 3) array, got {arr.dtype} {arr.shape}")
    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(arr, mode="RGB").save(buf, format="PNG", compress_level=1)
    elif fmt == "jpeg":
        Image.fromarray(arr, mode="RGB").save(buf, format="JPEG", quality=quality)
    else:
        raise ValueError(f"image format {fmt!r} is not supported; valid: png, jpeg")
    return base64.b64encode(buf.getvalue()).decode("ascii")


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


def create_app(planner: Any, *, max_request_bytes: int = 32 << 20, timeout_s: float = 120.0) -> Any:
    """The FastAPI app serving ``planner`` (see the module doc)."""
    from fastapi import FastAPI, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse
    from pydantic import BaseModel, Field

    from traj_vln_mj.planners.base import Stage1Request, Stage2Request

    class ResetBody(BaseModel):
        instruction: str = ""

    class Stage1Body(BaseModel):
        instruction: str
        history: list[str] = Field(default_factory=list, max_length=256)
        current: str
        call_index: int = 0

    class Stage2Body(BaseModel):
        stage1: Stage1Body
        stage1_answer: str
        down: str

    app = FastAPI(title="traj_vln_mj planner server", version="1")
    lock = threading.Lock()

    def error(status: int, reason: str) -> JSONResponse:
        return JSONResponse(status_code=status, content={"error": reason})

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "body"
            parts.append(f"{loc}: {e.get('msg', 'invalid')}")
        return error(422, "malformed request: " + "; ".join(parts))

    def to_stage1(body: Stage1Body) -> Stage1Request:
        return Stage1Request(
            instruction=body.instruction,
            history=tuple(decode_image(h, f"history[{i}]") for i, h in enumerate(body.history)),
            current=decode_image(body.current, "current"),
            call_index=body.call_index,
        )

    async def answer(fn: Any, build: Any) -> JSONResponse:
        try:
            request = build()
        except BadImageError as exc:
            return error(400, str(exc))

        def call() -> tuple[str, float]:
            with lock:
                t0 = time.perf_counter()
                text = fn(request)
                return text, time.perf_counter() - t0

        try:
            text, seconds = await asyncio.wait_for(asyncio.to_thread(call), timeout_s)
        except TimeoutError:
            return error(504, f"the planner did not answer within {timeout_s:g} s")
        except TrajVlnError as exc:
            return error(500, f"planner failed: {type(exc).__name__}: {exc}")
        except Exception as exc:  # the server must answer, whatever the planner raised
            return error(500, f"planner failed: {type(exc).__name__}: {exc}")
        if not isinstance(text, str):
            return error(500, f"planner answered {type(text).__name__}, not text")
        return JSONResponse({"text": text, "seconds": seconds})

    @app.get("/health")
    def health() -> dict[str, Any]:
        images = asdict(planner.images)
        return {
            "status": "ok",
            "planner": planner.name,
            "images": images,
            "coord_scale": float(planner.coord_scale),
        }

    @app.post("/reset")
    async def reset(body: ResetBody) -> dict[str, str]:
        await asyncio.to_thread(_locked, lock, planner.reset, body.instruction)
        return {"status": "ok"}

    @app.post("/stage1")
    async def stage1(body: Stage1Body) -> JSONResponse:
        return await answer(planner.stage1, lambda: to_stage1(body))

    @app.post("/stage2")
    async def stage2(body: Stage2Body) -> JSONResponse:
        return await answer(
            planner.stage2,
            lambda: Stage2Request(
                stage1=to_stage1(body.stage1),
                stage1_answer=body.stage1_answer,
                down=decode_image(body.down, "down"),
            ),
        )

    return _BodyLimit(app, max_request_bytes)


def _locked(lock: threading.Lock, fn: Any, *args: Any) -> Any:
    with lock:
        return fn(*args)


class _BodyLimit:
    """ASGI middleware: 413 for bodies over ``limit`` bytes (declared or streamed)."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app = app
        self.limit = int(limit)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(send)
            return
        seen = 0
        started = False

        async def limited_receive() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLargeError()
            return message

        async def tracking_send(message: dict) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLargeError:
            if not started:
                await self._reject(send)

    async def _reject(self, send: Any) -> None:
        body = (
            f'{{"error": "request body exceeds the limit of {self.limit} bytes '
            f'({self.limit / 2**20:g} MiB)"}}'
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLargeError(Exception):
    pass


@dataclass(frozen=True)
class ServerHandle:
    """A server running in a thread (see :func:`serve_in_thread`)."""

    url: str
    server: Any
    thread: threading.Thread

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the server to exit and wait for its thread."""
        self.server.should_exit = True
        self.thread.join(timeout_s)


def serve_in_thread(
    planner: Any,
    *,
    host: str = DEFAULT_HOST,
    port: int = 0,
    max_request_bytes: int = 32 << 20,
    timeout_s: float = 120.0,
) -> ServerHandle:
    """Serve ``planner`` from a daemon thread (``port=0`` picks a free port); call ``.stop()``."""
    import socket

    import uvicorn

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    port = sock.getsockname()[1]
    app = create_app(planner, max_request_bytes=max_request_bytes, timeout_s=timeout_s)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("the planner server did not start")
        time.sleep(0.02)
    return ServerHandle(f"http://{host}:{port}", server, thread)


def _parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option {item!r} must be KEY=VALUE")
        out[key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module doc)."""
    parser = argparse.ArgumentParser(
        prog="python -m traj_vln_mj.serve", description="Serve a planner over HTTP."
    )
    parser.add_argument(
        "--planner",
        required=True,
        help="planner spec: checkpoint dir, card .toml, card name, teacher, ...",
    )
    parser.add_argument(
        "--host",
        default=DEFAULT_HOST,
        help="address to bind (default 127.0.0.1: this machine only)",
    )
    parser.add_argument("--port", type=int, default=DEFAULT_PORT)
    parser.add_argument("--max-request-mb", type=float, default=32.0)
    parser.add_argument("--timeout-s", type=float, default=120.0)
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="planner option, e.g. device=cpu (repeatable)",
    )
    args = parser.parse_args(argv)
    if args.max_request_mb <= 0 or args.timeout_s <= 0:
        parser.error("--max-request-mb and --timeout-s must be > 0")

    import uvicorn

    from traj_vln_mj.planners import make_planner

    planner = make_planner(args.planner, **_parse_options(args.option))
    app = create_app(
        planner, max_request_bytes=int(args.max_request_mb * 2**20), timeout_s=args.timeout_s
    )
    print(f"serving planner {planner.name!r} on http://{args.host}:{args.port}", flush=True)
    try:
        uvicorn.run(app, host=args.host, port=args.port, log_level="info")
    finally:
        planner.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
