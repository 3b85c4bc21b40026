"""A planner behind HTTP: ``python -m traj_vln_mj.serve --planner SPEC``.

Serves any non-privileged planner spec the registry knows (a checkpoint directory, a policy card)
with FastAPI + uvicorn, so the simulator or the robot sends images and gets the planner's text;
``--planner http://HOST:PORT`` (:class:`traj_vln_mj.planners.remote.RemotePlanner`) is the client.
The request and answer bodies are the pydantic models of :mod:`traj_vln_mj.planners.wire`, shared
with the client.

Options: ``--host`` (default ``127.0.0.1``: loopback only unless told), ``--port`` (8765),
``--token-file FILE`` (the bearer tokens clients must send, :mod:`traj_vln_mj.planners.auth`;
else the environment variable ``TRAJVLN_PLANNER_TOKEN``), ``--insecure`` (serve a non-loopback
address without a token), ``--max-request-mb`` (32: larger bodies get 413), ``--timeout-s`` (120:
a call waiting and running longer gets 504 and is cancelled), ``--max-queued`` (64 evaluation
calls may wait), ``--max-robot-queued`` (8 robot calls may wait), ``--max-batch`` (8 calls per
batch call), ``--gather-ms`` (5: how long a batch waits for more calls), ``--session-cache-mb``
(2048), ``--session-cache-entries`` (64) and ``--session-max-age-s`` (300): the bounds of the
sessions' stage-1 caches, ``--shutdown-grace-s`` (30: on SIGINT/SIGTERM the calls already taken
are answered for this long), ``--access-log text|json``, ``--option KEY=VALUE`` (planner
options, e.g. ``device=cpu``).

The queue (:mod:`traj_vln_mj.serve_queue`): one worker thread owns the planner. Robot calls go
first: with tokens, those of a token whose name starts with ``robot-``; without, those sent with
``X-TrajVLN-Role: robot`` (``deploy`` sends it). Evaluation clients take turns (by token name,
else ``X-TrajVLN-Client``, else address). A call past the bound is answered 503 with
``Retry-After``. A planner with the batch form (``stage1_batch`` / ``stage2_batch``) answers the
calls of a stage gathered in one batch call; one without is asked call by call. A call whose
client times out (504) or disconnects is dropped if waiting, or cancelled at the planner's next
step (:class:`~traj_vln_mj.planners.cancel.Cancellable`) if running. Stage 1's cache is kept per
``X-TrajVLN-Session`` and handed back for its stage 2 (:mod:`traj_vln_mj.planners.session_cache`,
evicted by that session's ``/reset``, by age and by its bounds).

Every answer carries ``X-Request-Id`` (the client's, if it sent a valid one); each request gives
one access-log line (stderr) with it: text ``TIME REQUEST_ID access: PEER CLIENT "METHOD PATH"
STATUS MS ms``, or with ``--access-log json`` one object of those fields plus, for planner calls,
``priority``, ``session``, ``batch``, ``queued_ms`` and ``planner_ms`` (never a body, an image or
a token).

Authentication: with a token configured, every request but ``GET /health`` must carry
``Authorization: Bearer TOKEN`` with a listed token, or it is answered 401 ``{"error": reason}``
before anything else (its body is not read, the planner is not reached). Tokens are compared in
constant time and never logged; the access log (stderr) names each request's client by its
token's name. Binding an address other than loopback without a token is refused at start (one
line, exit 2) unless ``--insecure`` is given, which prints a warning line.

Endpoints (JSON; images are base64 PNG or JPEG of RGB uint8 arrays):

- ``GET /health`` -> ``{"status", "planner", "images": {history_count, history_size, current_size,
  down_size, patch_multiple}, "coord_scale", "queue": {queued, robot_queued, running, calls,
  batches, max_queued, max_batch}, "uptime_s"}`` (never needs a token: deploy polls it; cheap: it
  never waits for the planner)
- ``GET /whoami`` -> ``{"client": token name or null, "token_required"}`` (clients check their
  token with it when they are built)
- ``POST /reset`` ``{"instruction"}`` -> ``{"status": "ok"}``
- ``POST /stage1`` ``{"instruction", "history": [img...], "current": img, "call_index"}`` ->
  ``{"text", "seconds"}``
- ``POST /stage2`` ``{"stage1": <stage1 body>, "stage1_answer", "down": img}`` ->
  ``{"text", "seconds"}``

Every error is JSON ``{"error": reason}``: 400 undecodable images / invalid values, 401 no or a
wrong token, 404 / 405 no such endpoint, 413 too large, 422 malformed JSON or missing fields, 500
the planner failed, 503 the queue is full or the server is shutting down (with ``Retry-After``),
504 timed out. ``privileged`` is never sent over HTTP, so a privileged planner (the teacher) is
refused at start. A call past ``--timeout-s`` is answered 504 and CANCELLED: a
:class:`~traj_vln_mj.planners.cancel.Cancellable` planner (the VLM: a stopping criterion checked
at every decoding step) stops at its next step, the call returns and releases the planner for the
next request; a queued call whose client already got 504 is skipped.
"""

# No `from __future__ import annotations`: FastAPI must resolve the request models' annotations.
import asyncio
import contextlib
import ipaddress
import json
import logging
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from traj_vln_mj import cli
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.planners import make_planner, wire
from traj_vln_mj.planners.auth import TOKEN_ENV, ServerTokens, readable_by_others, server_tokens
from traj_vln_mj.planners.session_cache import SessionCache, SessionCacheConfig
from traj_vln_mj.planners.teacher import TeacherPlanner
from traj_vln_mj.planners.wire import (  # noqa: F401
    HEADER_ID,
    HEADER_ID_RULE,
    BadImageError,
    decode_image,
    encode_image,
)
from traj_vln_mj.serve_queue import (
    Call,
    CallCancelledError,
    CallResult,
    PlannerQueue,
    Priority,
    QueueConfig,
    QueueFullError,
    ShuttingDownError,
    Stage,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: The access log: one line per request naming its client (the token's name), never a token.
ACCESS_LOG = logging.getLogger("traj_vln_mj.serve.access")
#: Where the endpoints find the authenticated client's name in the ASGI scope.
_CLIENT_KEY = "traj_vln_mj.client"


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (``localhost``, ``127.0.0.0/8``, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # another host name: it may resolve to anything
        return False


def check_bind(host: str, port: int, tokens: ServerTokens | None, insecure: bool) -> str | None:
    """Refuse (:class:`ConfigError`) to serve a non-loopback ``host`` without a token unless
    ``insecure``; returns the warning line to print when it is served open that way."""
    if tokens is not None or is_loopback(host):
        return None
    if not insecure:
        raise ConfigError(
            f"--host {host} is not loopback and no token is configured, so anyone who can reach "
            f"port {port} could drive the planner; give --token-file FILE or set {TOKEN_ENV} "
            "(docs/deploy.md), or --insecure to serve it open anyway"
        )
    return (
        f"warning: --insecure: serving {host}:{port} WITHOUT a token; anyone who can reach the "
        "port can drive the planner"
    )


def check_servable(planner: Any) -> None:
    """Refuse a planner that needs the simulator's privileged truth (never sent over HTTP)."""

    if isinstance(planner, TeacherPlanner):
        raise ConfigError(
            f"planner {planner.name!r} is privileged (it reads the simulator's pose, goal and "
            "depth, which are never sent over HTTP) and cannot be served; serve a checkpoint "
            "directory or a policy card, and run the teacher in-process (--planner teacher)"
        )


class _TimedOutError(Exception):
    pass


class _GoneError(Exception):
    pass


class _BadHeaderError(Exception):
    pass


#: Where the endpoints leave a call's queue facts for the access log, in the ASGI scope.
_CALL_KEY = "traj_vln_mj.call"


def create_app(
    planner: Any,
    *,
    max_request_bytes: int = 32 << 20,
    timeout_s: float = 120.0,
    tokens: ServerTokens | None = None,
    queue: QueueConfig | None = None,
    caches: SessionCacheConfig | None = None,
) -> Any:
    """The ASGI app serving ``planner`` (see the module doc): ``tokens`` (None: none needed)
    guard every endpoint but ``GET /health``; ``queue`` bounds the call queue and its batches,
    ``caches`` the sessions' stage-1 caches; refuses a privileged planner. The app's
    ``close(timeout_s)`` stops its queue (refusing new calls) once the server stopped."""
    from fastapi import FastAPI, Request
    from fastapi.exceptions import RequestValidationError
    from fastapi.responses import JSONResponse
    from starlette.exceptions import HTTPException

    check_servable(planner)
    app = FastAPI(title="traj_vln_mj planner server", version="1")
    session_caches = SessionCache(caches)
    calls = PlannerQueue(planner, queue, caches=session_caches)
    started = time.monotonic()

    def error(status: int, reason: str, headers: dict | None = None) -> JSONResponse:
        body = wire.ErrorBody(error=reason).model_dump()
        return JSONResponse(status_code=status, content=body, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body") or "body"
            parts.append(f"{loc}: {e.get('msg', 'invalid')}")
        return error(422, "malformed request: " + "; ".join(parts))

    @app.exception_handler(HTTPException)
    async def _http(_: Request, exc: HTTPException) -> JSONResponse:
        return error(exc.status_code, str(exc.detail))

    @app.exception_handler(Exception)
    async def _any(_: Request, exc: Exception) -> JSONResponse:  # the server must answer JSON
        return error(500, f"server error: {type(exc).__name__}: {exc}")

    def caller(request: Request) -> tuple[Priority, str, str]:
        """(priority, the client whose turn it is, the session) of a request."""
        headers = request.headers
        role = headers.get(wire.ROLE_HEADER, "eval").strip().lower()
        if role not in wire.ROLES:
            raise _BadHeaderError(
                f"{wire.ROLE_HEADER} {role[:32]!r} is invalid; valid: {', '.join(wire.ROLES)}"
            )
        session = _header_id(headers, wire.SESSION_HEADER) or ""
        client = request.scope.get(_CLIENT_KEY)
        if tokens is not None:  # only the token decides: a header cannot promote a client
            priority = Priority.ROBOT if str(client).startswith("robot-") else Priority.EVAL
            return priority, str(client), session
        peer = (request.scope.get("client") or ("-", 0))[0]
        who = _header_id(headers, wire.CLIENT_HEADER) or str(peer)
        return (Priority.ROBOT if role == "robot" else Priority.EVAL), who, session

    async def run(request: Request, stage: Stage, build: Any) -> tuple[Any, JSONResponse | None]:
        """Queue the call ``build()`` makes (off the event loop) and wait for its answer, the
        client's timeout or its going away; (result, None) or (None, the error answer)."""
        try:
            priority, client, session = caller(request)
            payload = await asyncio.to_thread(build)
        except (_BadHeaderError, BadImageError) as exc:
            return None, error(400, str(exc))
        facts: dict[str, object] = {"priority": priority.name.lower(), "session": session or None}
        request.scope[_CALL_KEY] = facts
        call = Call(stage, payload, session=session, client=client, priority=priority)
        try:
            future = calls.submit(call)
        except QueueFullError as exc:
            return None, error(503, str(exc), {"Retry-After": str(exc.retry_after_s)})
        except ShuttingDownError as exc:
            return None, error(503, str(exc), {"Retry-After": "5"})
        try:
            result = await _wait(future, request.receive, timeout_s)
        except (_TimedOutError, _GoneError, asyncio.CancelledError):
            calls.cancel(call)  # the planner stops at its next step (or never starts it)
            raise
        facts.update(
            batch=result.batch,
            queued_ms=round(result.waited_s * 1e3, 1),
            planner_ms=round(result.seconds * 1e3, 1),
        )
        return result, None

    def failed(exc: Exception, stage: Stage) -> JSONResponse:
        """The answer to a call that raised ``exc`` (the planner's own error: 500)."""
        verb = "reset" if stage is Stage.RESET else "answer"
        if isinstance(exc, _TimedOutError):
            return error(504, f"the planner did not {verb} within {timeout_s:g} s")
        if isinstance(exc, _GoneError):
            return error(499, "the client went away")  # nobody reads it
        if isinstance(exc, (CallCancelledError, ShuttingDownError)):
            return error(503, str(exc), {"Retry-After": "5"})
        what = "planner reset failed" if stage is Stage.RESET else "planner failed"
        return error(500, f"{what}: {type(exc).__name__}: {exc}")

    async def answer(request: Request, stage: Stage, build: Any) -> JSONResponse:
        try:
            result, refused = await run(request, stage, build)
        except Exception as exc:  # the server must answer, whatever the planner raised
            return failed(exc, stage)
        if refused is not None:
            return refused
        if stage is Stage.RESET:
            return JSONResponse(wire.ResetAnswer().model_dump())
        if not isinstance(result.text, str):
            return error(500, f"planner answered {type(result.text).__name__}, not text")
        return JSONResponse(wire.Answer(text=result.text, seconds=result.seconds).model_dump())

    @app.get("/health")
    async def health() -> wire.Health:
        stats = calls.stats()
        return wire.Health(
            planner=planner.name,
            images=planner.images,
            coord_scale=float(planner.coord_scale),
            queue=wire.QueueHealth(
                **stats._asdict(), max_queued=calls.config.max_queued, max_batch=calls.max_batch
            ),
            uptime_s=round(time.monotonic() - started, 3),
        )

    @app.get("/whoami")
    def whoami(request: Request) -> wire.WhoAmI:
        return wire.WhoAmI(client=request.scope.get(_CLIENT_KEY), token_required=tokens is not None)

    @app.post("/reset")
    async def reset(body: wire.ResetBody, request: Request) -> JSONResponse:
        return await answer(request, Stage.RESET, lambda: body.instruction)

    @app.post("/stage1")
    async def stage1(body: wire.Stage1Body, request: Request) -> JSONResponse:
        return await answer(request, Stage.STAGE1, lambda: wire.stage1_request(body))

    @app.post("/stage2")
    async def stage2(body: wire.Stage2Body, request: Request) -> JSONResponse:
        return await answer(request, Stage.STAGE2, lambda: wire.stage2_request(body))

    return _TokenGate(_BodyLimit(app, max_request_bytes), tokens, calls)


def _header_id(headers: Any, name: str) -> str | None:
    """The id a client sent in header ``name`` (None: none); :class:`_BadHeaderError` for one
    that is not :data:`~traj_vln_mj.planners.wire.HEADER_ID`."""
    value = headers.get(name)
    if value is None:
        return None
    if not HEADER_ID.fullmatch(value):
        raise _BadHeaderError(f"{name} must be {HEADER_ID_RULE}")
    return value


async def _wait(future: Any, receive: Any, timeout_s: float) -> CallResult:
    """``future``'s result; :class:`_TimedOutError` past ``timeout_s``, :class:`_GoneError` once
    the client disconnected (its ``http.disconnect``)."""
    waiter = asyncio.wrap_future(future)
    waiter.add_done_callback(lambda f: f.cancelled() or f.exception())  # retrieved, always
    gone = asyncio.ensure_future(_disconnected(receive))
    try:
        done, _ = await asyncio.wait(
            {waiter, gone}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED
        )
    finally:
        gone.cancel()
    if waiter in done:
        return waiter.result()
    raise _GoneError() if gone in done else _TimedOutError()


async def _disconnected(receive: Any) -> None:
    """Return once the client has gone (the request body was read before)."""
    while (await receive())["type"] != "http.disconnect":
        pass


class _TokenGate:
    """ASGI middleware: 401 for a request without a listed bearer token (``GET /health`` needs
    none), before the body is read; a request id in every answer (the client's
    ``X-Request-Id`` if it sent a valid one); one access-log line per request naming its client.
    ``close(timeout_s)`` stops the call queue (after the server stopped)."""

    def __init__(self, app: Any, tokens: ServerTokens | None, queue: PlannerQueue) -> None:
        self.app = app
        self.tokens = tokens
        self.queue = queue

    def close(self, timeout_s: float | None = None) -> None:
        """Refuse new calls, fail the waiting ones, wait for the running one (``timeout_s``)."""
        self.queue.close(timeout_s)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "websocket":  # no endpoint speaks it: refused, token or not
            await send({"type": "websocket.close", "code": 1008})
            return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        headers = dict(scope.get("headers") or [])
        rid = _request_id(headers.get(b"x-request-id"))
        rid_header = (b"x-request-id", rid.encode())
        open_path = scope["method"] in ("GET", "HEAD") and scope["path"] == "/health"
        client, refused = None, None
        if self.tokens is not None and not open_path:
            client, refused = self._client(headers.get(b"authorization"))
        if refused is not None:
            await _send_json(send, 401, refused[1], [(b"www-authenticate", b"Bearer"), rid_header])
            self._log(scope, rid, client, 401, t0, refused[0], open_path)
            return
        scope[_CLIENT_KEY] = client
        status = [0]

        async def tracking_send(message: dict) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
                message = {**message, "headers": [*message.get("headers", ()), rid_header]}
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        finally:
            self._log(scope, rid, client, status[0], t0, None, open_path)

    def _client(self, header: bytes | None) -> tuple[str | None, tuple[str, str] | None]:
        """(client name, None) for a listed token; (None, (log note, 401 reason)) otherwise."""
        if header is None:
            return None, (
                "no token",
                f"this server needs a token: send 'Authorization: Bearer TOKEN' (clients: "
                f"--planner-token-file FILE or {TOKEN_ENV})",
            )
        scheme, _, presented = header.partition(b" ")
        if scheme.lower() != b"bearer" or not presented.strip():
            return None, ("not bearer", "the Authorization header must be 'Bearer TOKEN'")
        name = self.tokens.client(presented.strip()) if self.tokens is not None else None
        if name is None:
            return None, ("wrong token", "the token is not accepted by this server")
        return name, None

    @staticmethod
    def _log(
        scope: dict, rid: str, client: str | None, status: int, t0: float, note: Any, quiet: bool
    ) -> None:
        peer = scope.get("client") or ("-", 0)
        ms = (time.perf_counter() - t0) * 1e3
        line = (
            f'{peer[0]}:{peer[1]} {client or "-"} "{scope["method"]} {scope["path"]}" {status} '
            f"{ms:.0f} ms" + (f" ({note})" if note else "")
        )
        fields = {
            "request_id": rid,
            "peer": f"{peer[0]}:{peer[1]}",
            "client": client,
            "method": scope["method"],
            "path": scope["path"],
            "status": status,
            "ms": round(ms, 1),
            "note": note,
            **(scope.get(_CALL_KEY) or {}),
        }
        # /health at debug level: deploy polls it every second while the robot walks
        ACCESS_LOG.log(
            logging.DEBUG if quiet else logging.INFO,
            line,
            extra={"request_id": rid, "access": fields},
        )


def _request_id(sent: bytes | None) -> str:
    """The client's request id if it is a valid one (``HEADER_ID``), else a new random one."""
    if sent is not None:
        text = sent.decode("latin-1")
        if HEADER_ID.fullmatch(text):
            return text
    return uuid.uuid4().hex[:16]


async def _send_json(send: Any, status: int, reason: str, headers: list | None = None) -> None:
    """An ``{"error": reason}`` answer straight from the ASGI layer."""
    body = json.dumps({"error": reason}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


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
        mib = self.limit / 2**20
        await _send_json(
            send, 413, f"request body exceeds the limit of {self.limit} bytes ({mib:g} MiB)"
        )


class _TooLargeError(Exception):
    pass


@dataclass(frozen=True)
class ServerHandle:
    """A server running in a thread (see :func:`serve_in_thread`); ``app`` is its ASGI app."""

    url: str
    server: Any
    thread: threading.Thread
    app: Any = None

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the server to exit (it answers the calls it has, within its grace time), wait for
        its thread, then stop the call queue."""
        self.server.should_exit = True
        self.thread.join(timeout_s)
        if self.app is not None:
            self.app.close(timeout_s)


def serve_in_thread(
    planner: Any,
    *,
    host: str = DEFAULT_HOST,
    port: int = 0,
    max_request_bytes: int = 32 << 20,
    timeout_s: float = 120.0,
    tokens: ServerTokens | None = None,
    insecure: bool = False,
    queue: QueueConfig | None = None,
    caches: SessionCacheConfig | None = None,
    shutdown_grace_s: float = 30.0,
) -> ServerHandle:
    """Serve ``planner`` from a daemon thread (``port=0`` picks a free port); call ``.stop()``.
    ``tokens`` and ``insecure`` as ``--token-file`` and ``--insecure`` (:func:`check_bind`);
    ``queue`` and ``caches`` as in :func:`create_app`."""
    import socket

    import uvicorn

    warning = check_bind(host, port, tokens, insecure)
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    app = create_app(
        planner,
        max_request_bytes=max_request_bytes,
        timeout_s=timeout_s,
        tokens=tokens,
        queue=queue,
        caches=caches,
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        app.close(1.0)  # its queue's worker thread
        raise
    port = sock.getsockname()[1]
    config = uvicorn.Config(
        app,
        log_level="warning",
        lifespan="off",
        access_log=False,
        # uvicorn annotates int | None; it is an asyncio.timeout() delay (float seconds)
        timeout_graceful_shutdown=shutdown_grace_s,  # type: ignore[arg-type]
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            app.close(1.0)
            raise RuntimeError("the planner server did not start")
        time.sleep(0.02)
    return ServerHandle(f"http://{host}:{port}", server, thread, app)


def _parse_options(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option {item!r} must be KEY=VALUE")
        out[key] = value
    return out


#: How the access log's lines look on stderr.
AccessLogFormat = Literal["text", "json"]
ACCESS_LOG_FORMATS: tuple[AccessLogFormat, ...] = ("text", "json")


@dataclass(frozen=True, kw_only=True)
class ServeArgs:
    """Serve a planner over HTTP."""

    planner: str
    """Planner spec: checkpoint dir, card .toml, card name, teacher, ..."""
    host: str = DEFAULT_HOST
    """Address to bind (default 127.0.0.1: this machine only)."""
    port: int = DEFAULT_PORT
    token_file: Path | None = None
    """Bearer tokens clients must send, one per line, [name:]token (else $TRAJVLN_PLANNER_TOKEN)."""
    insecure: tyro.conf.FlagCreatePairsOff[bool] = False
    """Serve a non-loopback --host without a token (anyone reaching it drives the planner)."""
    max_request_mb: float = 32.0
    timeout_s: float = 120.0
    max_queued: int = 64
    """Evaluation calls that may wait (more: 503)."""
    max_robot_queued: int = 8
    """Robot calls that may wait (more: 503)."""
    max_batch: int = 8
    """Most calls answered by one batch call."""
    gather_ms: float = 5.0
    """How long a batch waits for more calls."""
    session_cache_mb: float = 2048.0
    """Memory for the sessions' stage-1 caches."""
    session_cache_entries: int = 64
    """Most stage-1 caches kept."""
    session_max_age_s: float = 300.0
    """A stage-1 cache older is dropped."""
    shutdown_grace_s: float = 30.0
    """On SIGINT/SIGTERM, seconds to finish the calls already taken."""
    access_log: AccessLogFormat = "text"
    """Access log lines on stderr: text, or one JSON object per line."""
    option: Annotated[
        tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="KEY=VALUE")
    ] = ()
    """Planner option, e.g. device=cpu (repeatable)."""


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module doc); uvicorn's own graceful shutdown takes the signals."""
    return cli.run(
        ServeArgs, serve, argv, prog="python -m traj_vln_mj.serve", signals=cli.Signals.OWN
    )


def _build_app(args: ServeArgs) -> tuple[Any, Any, Any, str | None]:
    """(planner, app, tokens, bind warning) of the arguments; bad input raises before the model
    loads where it can."""
    if args.max_request_mb <= 0 or args.timeout_s <= 0:
        raise ConfigError("--max-request-mb and --timeout-s must be > 0")
    queue = QueueConfig(
        max_queued=args.max_queued,
        max_robot_queued=args.max_robot_queued,
        max_batch=args.max_batch,
        gather_s=args.gather_ms / 1e3,
    )
    caches = SessionCacheConfig(
        max_entries=args.session_cache_entries,
        max_bytes=max(1, int(args.session_cache_mb * 2**20)),
        max_age_s=args.session_max_age_s,
    )
    if not args.shutdown_grace_s >= 0:
        raise ConfigError(f"--shutdown-grace-s must be >= 0, got {args.shutdown_grace_s:g}")
    tokens = server_tokens(args.token_file)
    warning = check_bind(args.host, args.port, tokens, args.insecure)  # before the model loads

    planner = make_planner(args.planner, **_parse_options(list(args.option)))
    try:
        app = create_app(
            planner,
            max_request_bytes=int(args.max_request_mb * 2**20),
            timeout_s=args.timeout_s,
            tokens=tokens,
            queue=queue,
            caches=caches,
        )
    except BaseException:
        planner.close()
        raise
    return planner, app, tokens, warning


def serve(args: ServeArgs) -> int:
    """Serve until SIGINT/SIGTERM (uvicorn's graceful shutdown); returns the exit code."""
    import uvicorn

    planner, app, tokens, warning = _build_app(args)
    if args.token_file is not None and readable_by_others(args.token_file):
        warning = f"warning: other users can read the token file {args.token_file}; chmod 600 it"
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    clients = f"clients {', '.join(tokens.names)} ({tokens.source})" if tokens else "no token"
    print(
        f"serving planner {planner.name!r} on http://{args.host}:{args.port}, {clients}",
        flush=True,
    )
    try:
        with _access_log_on_stderr(args.access_log):  # uvicorn's own names no client
            uvicorn.run(
                app,
                host=args.host,
                port=args.port,
                log_level="info",
                access_log=False,
                # uvicorn annotates int | None; float seconds work (asyncio.timeout)
                timeout_graceful_shutdown=args.shutdown_grace_s,  # type: ignore[arg-type]
            )
    finally:
        app.close(args.shutdown_grace_s + args.timeout_s)
        planner.close()
    return 0


class _AccessFormatter(logging.Formatter):
    """``TIME REQUEST_ID access: LINE`` (text), or the record's fields as one JSON object: time,
    request id, peer, client, method, path, status, ms, note, and for planner calls priority,
    session, batch, queued_ms, planner_ms (json). Never a body, an image or a token."""

    def __init__(self, fmt: AccessLogFormat) -> None:
        super().__init__()
        self.fmt = fmt

    def format(self, record: logging.LogRecord) -> str:
        rid = getattr(record, "request_id", "-")
        if self.fmt == "json":
            fields = getattr(record, "access", None) or {"message": record.getMessage()}
            return json.dumps({"time": self.formatTime(record), "request_id": rid, **fields})
        return f"{self.formatTime(record)} {rid} access: {record.getMessage()}"


@contextlib.contextmanager
def _access_log_on_stderr(fmt: AccessLogFormat = "text") -> Iterator[None]:
    """:data:`ACCESS_LOG`'s info lines on stderr while the server runs (then as before)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_AccessFormatter(fmt))
    level, propagate = ACCESS_LOG.level, ACCESS_LOG.propagate
    ACCESS_LOG.addHandler(handler)
    ACCESS_LOG.setLevel(logging.INFO)
    ACCESS_LOG.propagate = False
    try:
        yield
    finally:
        ACCESS_LOG.removeHandler(handler)
        ACCESS_LOG.setLevel(level)
        ACCESS_LOG.propagate = propagate


if __name__ == "__main__":
    sys.exit(main())
