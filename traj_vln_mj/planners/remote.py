"""Client of a ``python -m traj_vln_mj.serve`` planner server: ``--planner http://HOST:PORT``.

``RemotePlanner(spec, **options)`` asks ``GET /health`` for the served planner's name, image
config and coordinate scale, then sends each stage as JSON with base64 images (``privileged`` is
never sent), built and read with the models of :mod:`traj_vln_mj.planners.wire`, the server's
own. Options: ``timeout_s`` (per request, default 120), ``connect_timeout_s`` (10),
``image_format`` (``png`` lossless, or ``jpeg``), ``jpeg_quality`` (95). Any failure (unreachable
server, timeout, an error status) raises :class:`~traj_vln_mj.errors.PlannerError` with the
server's reason.
"""

from __future__ import annotations

from typing import Any

from traj_vln_mj.errors import ConfigError, PlannerError
from traj_vln_mj.planners import wire
from traj_vln_mj.planners.base import ExecutionMode, Stage1Request, Stage2Request

_OPTIONS = ("timeout_s", "connect_timeout_s", "image_format", "jpeg_quality")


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
        self._client = httpx.Client(base_url=self.url, timeout=timeout)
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

    def _call(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        import httpx

        payload = body.model_dump() if body is not None else None
        try:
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
            raise PlannerError(
                f"planner server {self.url}{path} answered {response.status_code}: {reason or data}"
            )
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
