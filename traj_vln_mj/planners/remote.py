"""Client of a ``python -m traj_vln_mj.serve`` planner server: ``--planner http://HOST:PORT``.

``RemotePlanner(spec, **options)`` asks ``GET /health`` for the served planner's name, image
config and coordinate scale, then checks its token with ``GET /whoami``, then sends each stage as
JSON with base64 images (``privileged`` is never sent), built and read with the models of
:mod:`traj_vln_mj.planners.wire`, the server's own. Options: ``timeout_s`` (per request, default
120), ``connect_timeout_s`` (10), ``image_format`` (``png`` lossless, or ``jpeg``),
``jpeg_quality`` (95), ``token_file`` (a file holding the bearer token; else the environment
variable ``TRAJVLN_PLANNER_TOKEN``; :func:`traj_vln_mj.planners.auth.client_token`), ``role``
(``robot`` or ``eval``, sent as ``X-TrajVLN-Role``: a robot's calls go ahead of an evaluation's on
a server without tokens; ``deploy`` sends ``robot``), ``client_id`` (sent as ``X-TrajVLN-Client``:
evaluation clients share the server in turn by it when there are no tokens), ``session`` (sent as
``X-TrajVLN-Session`` with every call so the server keeps this conversation's stage-1 cache for
its stage 2; default a random id per client). A server answering 503 (its queue is full) is asked
again after its ``Retry-After``, for at most ``timeout_s`` in all. A server
that needs a token and gets none or a wrong one fails the build with
:class:`PlannerAuthError` (one line naming what to set), before anything is asked of the
planner. Any other failure (unreachable server, timeout, an error status) raises
:class:`~traj_vln_mj.errors.PlannerError` with the server's reason. The token is never part of
a message.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

from traj_vln_mj.errors import ConfigError, PlannerError
from traj_vln_mj.planners import wire
from traj_vln_mj.planners.auth import TOKEN_ENV, ClientToken, client_token
from traj_vln_mj.planners.base import ExecutionMode, Stage1Request, Stage2Request

_OPTIONS = (
    "timeout_s",
    "connect_timeout_s",
    "image_format",
    "jpeg_quality",
    "token_file",
    "role",
    "client_id",
    "session",
)
#: Longest a 503's Retry-After is waited at once (seconds).
_MAX_RETRY_AFTER_S = 10.0


class PlannerAuthError(PlannerError):
    """The planner server refused this client's token (or its missing token): 401.
    ``reason`` is the server's."""

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason


class RemotePlanner:
    """A planner answering over HTTP. See the module doc."""

    def __init__(self, spec: str, **options: Any) -> None:
        import httpx

        unknown = sorted(set(options) - set(_OPTIONS))
        if unknown:
            raise ConfigError(
                f"unknown remote planner option(s) {', '.join(unknown)}; valid: "
                f"{', '.join(_OPTIONS)}"
            )
        if not spec.startswith(("http://", "https://")):
            raise ConfigError(f"remote planner spec {spec!r} must start with http:// or https://")
        self.url = spec.rstrip("/")
        self.timeout_s = float(options.get("timeout_s", 120.0))
        self.image_format = str(options.get("image_format", "png")).lower()
        if self.image_format not in ("png", "jpeg"):
            raise ConfigError(f"image_format {self.image_format!r} is invalid; valid: png, jpeg")
        self.jpeg_quality = int(options.get("jpeg_quality", 95))
        timeout = httpx.Timeout(self.timeout_s, connect=float(options.get("connect_timeout_s", 10)))
        token = client_token(options.get("token_file"))
        headers = _identity_headers(options)
        if token is not None:
            headers["Authorization"] = f"Bearer {token.value}"
        self.session = headers[wire.SESSION_HEADER]
        self._client = httpx.Client(base_url=self.url, timeout=timeout, headers=headers)
        try:
            self._connect(token)
        except BaseException:
            self._client.close()
            raise

    def _connect(self, token: ClientToken | None) -> None:
        """The served planner's config from ``/health``, then the token checked (``/whoami``)."""
        health_data = self._call("GET", "/health")
        try:
            health = wire.Health.model_validate(health_data)
            self.images = health.images
            self.coord_scale = float(health.coord_scale)
            self.execution = ExecutionMode.TRAJECTORY
            self.remote_name = health.planner
        except (TypeError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
            raise PlannerError(
                f"planner server {self.url} sent an unexpected /health answer "
                f"{health_data!r}: {exc}"
            ) from exc
        self.name = f"remote:{self.remote_name}"
        self.last_call: dict[str, Any] = {}
        self.client_name = self._whoami(token)

    def _whoami(self, token: ClientToken | None) -> str | None:
        """The name the server knows this client's token by (None: it needs no token)."""
        try:
            data = self._call("GET", "/whoami")
        except PlannerAuthError as exc:
            if token is None:
                raise PlannerAuthError(
                    f"planner server {self.url} needs a token: give --planner-token-file FILE "
                    f"(a file holding the token) or set {TOKEN_ENV}"
                ) from None
            raise PlannerAuthError(
                f"planner server {self.url} did not accept the token of {token.source}; give "
                f"--planner-token-file FILE or set {TOKEN_ENV} with a token the server lists "
                f"({exc.reason})"
            ) from None
        try:
            return wire.WhoAmI.model_validate(data).client
        except ValueError:
            raise PlannerError(
                f"planner server {self.url} sent an unexpected /whoami answer {data!r}"
            ) from None

    def _call(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        import httpx

        payload = body.model_dump() if body is not None else None
        deadline = time.monotonic() + self.timeout_s
        try:
            response = self._client.request(method, path, json=payload)
            while (wait := _busy_wait(response, deadline)) is not None:  # the queue was full
                time.sleep(wait)
                response = self._client.request(method, path, json=payload)
        except httpx.TimeoutException as exc:
            raise PlannerError(
                f"planner server {self.url}{path} timed out after "
                f"{self.timeout_s:g} s ({type(exc).__name__})"
            ) from exc
        except httpx.HTTPError as exc:
            raise PlannerError(f"cannot reach planner server {self.url}{path}: {exc}") from exc
        try:
            data = response.json()
        except ValueError:
            data = {"error": response.text[:300]}
        if response.status_code != 200:
            reason = data.get("error") if isinstance(data, dict) else None
            message = (
                f"planner server {self.url}{path} answered {response.status_code}: {reason or data}"
            )
            if response.status_code == 401:
                raise PlannerAuthError(message, str(reason or data))
            raise PlannerError(message)
        if not isinstance(data, dict):
            raise PlannerError(f"planner server {self.url}{path} sent {data!r}, not an object")
        return data

    def _body(self, build: Any, request: Any) -> Any:
        try:
            return build(request, self.image_format, self.jpeg_quality)
        except ValueError as exc:  # an image that is not RGB uint8
            raise PlannerError(str(exc)) from exc

    def _text(self, data: dict[str, Any], path: str) -> str:
        try:
            answer = wire.Answer.model_validate(data)
        except ValueError:
            raise PlannerError(f"planner server {self.url}{path} sent no text: {data!r}") from None
        self.last_call = {"seconds": answer.seconds, "text": answer.text}
        return answer.text

    def reset(self, instruction: str) -> None:
        """Start an episode on the server."""
        self._call("POST", "/reset", wire.ResetBody(instruction=instruction))

    def stage1(self, request: Stage1Request) -> str:
        """The served planner's stage-1 text."""
        body = self._body(wire.stage1_body, request)
        return self._text(self._call("POST", "/stage1", body), "/stage1")

    def stage2(self, request: Stage2Request) -> str:
        """The served planner's stage-2 text."""
        body = self._body(wire.stage2_body, request)
        return self._text(self._call("POST", "/stage2", body), "/stage2")

    def close(self) -> None:
        """Close the connection pool (the server keeps running)."""
        self._client.close()


def _identity_headers(options: dict[str, Any]) -> dict[str, str]:
    """The role, client id and session headers of the ``role``, ``client_id`` and ``session``
    options (:class:`ConfigError` for an invalid one, naming what is valid)."""
    headers = {}
    role = options.get("role")
    if role is not None:
        if role not in wire.ROLES:
            raise ConfigError(f"remote planner role {role!r} is invalid; valid: robot, eval")
        headers[wire.ROLE_HEADER] = str(role)
    session = options.get("session") or uuid.uuid4().hex[:16]
    for name, value in (("client_id", options.get("client_id")), ("session", session)):
        if value is not None and not wire.HEADER_ID.fullmatch(str(value)):
            raise ConfigError(
                f"remote planner {name} {value!r} is invalid; valid: {wire.HEADER_ID_RULE}"
            )
    if options.get("client_id") is not None:
        headers[wire.CLIENT_HEADER] = str(options["client_id"])
    headers[wire.SESSION_HEADER] = str(session)
    return headers


def _busy_wait(response: Any, deadline: float) -> float | None:
    """Seconds to wait before asking again after a 503 with ``Retry-After`` (None: do not,
    the answer stands: not 503, no Retry-After, or past ``deadline``)."""
    if response.status_code != 503:
        return None
    try:
        wait = min(float(response.headers.get("retry-after", "")), _MAX_RETRY_AFTER_S)
    except ValueError:
        return None
    return wait if time.monotonic() + wait < deadline else None
