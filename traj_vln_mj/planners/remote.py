"""Client of a ``python -m traj_vln_mj.serve`` planner server: ``--planner http://HOST:PORT``.

``RemotePlanner(spec, **options)`` asks ``GET /health`` for the served planner's name, image
config and coordinate scale, then sends each stage as JSON with base64 images (``privileged`` is
never sent). Options: ``timeout_s`` (per request, default 120), ``connect_timeout_s`` (10),
``image_format`` (``png`` lossless, or ``jpeg``), ``jpeg_quality`` (95). Any failure (unreachable
server, timeout, an error status) raises :class:`~traj_vln_mj.errors.PlannerError` with the
server's reason.
"""

from __future__ import annotations

from typing import Any

from traj_vln_mj.errors import ConfigError, PlannerError
from traj_vln_mj.planners.base import ExecutionMode, ImageConfig, Stage1Request, Stage2Request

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
        health = self._call("GET", "/health")
        try:
            img = health["images"]
            self.images = ImageConfig(
                history_count=int(img["history_count"]),
                history_size=tuple(img["history_size"]),
                current_size=tuple(img["current_size"]),
                down_size=tuple(img["down_size"]),
                patch_multiple=int(img["patch_multiple"]),
            )
            self.coord_scale = float(health["coord_scale"])
            self.execution = ExecutionMode.TRAJECTORY
            self.remote_name = str(health["planner"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PlannerError(
                f"planner server {self.url} sent an unexpected /health answer {health!r}: {exc}"
            ) from exc
        self.name = f"remote:{self.remote_name}"
        self.last_call: dict[str, Any] = {}

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        import httpx

        try:
            response = self._client.request(method, path, json=body)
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

    def _img(self, image: Any) -> str:
        from traj_vln_mj.serve import encode_image

        try:
            return encode_image(image, self.image_format, self.jpeg_quality)
        except ValueError as exc:
            raise PlannerError(str(exc)) from exc

    def _stage1_body(self, request: Stage1Request) -> dict[str, Any]:
        return {
            "instruction": request.instruction,
            "history": [self._img(h) for h in request.history],
            "current": self._img(request.current),
            "call_index": int(request.call_index),
        }

    def _text(self, data: dict[str, Any], path: str) -> str:
        text = data.get("text")
        if not isinstance(text, str):
            raise PlannerError(f"planner server {self.url}{path} sent no text: {data!r}")
        self.last_call = {"seconds": data.get("seconds"), "text": text}
        return text

    def reset(self, instruction: str) -> None:
        """Start an episode on the server."""
        self._call("POST", "/reset", {"instruction": instruction})

    def stage1(self, request: Stage1Request) -> str:
        """The served planner's stage-1 text."""
        return self._text(self._call("POST", "/stage1", self._stage1_body(request)), "/stage1")

    def stage2(self, request: Stage2Request) -> str:
        """The served planner's stage-2 text."""
        body = {
            "stage1": self._stage1_body(request.stage1),
            "stage1_answer": request.stage1_answer,
            "down": self._img(request.down),
        }
        return self._text(self._call("POST", "/stage2", body), "/stage2")

    def close(self) -> None:
        """Close the connection pool (the server keeps running)."""
        self._client.close()
