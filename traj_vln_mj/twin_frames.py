"""The twin's camera frames over loopback HTTP: :class:`FrameServer` (twin) and :class:`TwinFrames`.

Transport (documented in docs/deploy.md): plain HTTP/1.1 on ``127.0.0.1`` (never another
interface), port chosen by the twin (``--frames-port``, 0 = any free one; the twin prints its URL).

- ``GET /identity`` -> JSON ``{"domain", "interface", "participant", "instance"}``: the twin's DDS
  domain, interface and participant GUID, and its per-start instance id.
- ``GET /fault?fsm=ID`` or ``?motor=SLOT&word=N`` (rehearsal): a takeover (the FSM changes as
  with the remote, no RPC) or a motor error word on ``rt/lowstate`` (0 clears); answers
  ``{"ok": true}``.
- ``GET /cameras`` -> JSON ``{"cameras": [names]}``.
- ``GET /intrinsics?camera=NAME`` -> JSON ``{"fx", "fy", "cx", "cy", "width", "height"}`` (pixels).
- ``GET /frame?camera=NAME&depth=1`` -> an ``.npz`` (``application/octet-stream``) with ``rgb``
  uint8 (H, W, 3), ``depth`` float32 (H, W) z-depth in metres (NaN: none; all NaN when
  ``depth=0``), ``world_T_cam`` and ``base_T_cam`` float64 (4, 4) (the OpenCV optical frame at the
  TRUE pose in the world and in the true base frame), ``intrinsics`` float64 [fx, fy, cx, cy, W,
  H], ``time`` (twin seconds), ``camera``, and the twin's ``domain`` and ``instance`` (every frame
  says which twin rendered it).
- An unknown camera or path answers 404 with a one-line text naming the valid ones.

The server renders on one thread of its own (its GL context lives there) from a copy of the
simulation state taken under the twin's lock, so rendering never stalls the simulation.
:class:`TwinFrames` is the client side: a frame source with ``frame(camera, depth=...)`` and
``intrinsics(camera)``, for ``deploy --camera twin``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import threading
import urllib.error
import urllib.parse
import urllib.request
from http.server import BaseHTTPRequestHandler, HTTPServer
from typing import Any

import numpy as np

from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.frames import Frame
from traj_vln_mj.geometry import Intrinsics, invert_transform, world_T_base_from_pose2d

HOST = "127.0.0.1"


class FrameTransportError(TrajVlnError, RuntimeError):
    """The twin's frame server could not be reached or answered an error."""


class FrameIdentityError(FrameTransportError):
    """A frame came from another twin than the one deploy commands."""


def encode_frame(
    frame: Frame, base_T_cam: np.ndarray, *, domain: int = -1, instance: str = ""
) -> bytes:
    """A frame as the ``.npz`` bytes of ``GET /frame`` (see the module docstring)."""
    k = frame.intrinsics
    buf = io.BytesIO()
    np.savez(
        buf,
        rgb=np.ascontiguousarray(frame.rgb, dtype=np.uint8),
        depth=np.ascontiguousarray(frame.depth, dtype=np.float32),
        world_T_cam=np.asarray(frame.world_T_cam, dtype=np.float64),
        base_T_cam=np.asarray(base_T_cam, dtype=np.float64),
        intrinsics=np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], dtype=np.float64),
        time=np.array(float(frame.time)),
        camera=np.array(frame.camera),
        domain=np.array(int(domain)),
        instance=np.array(str(instance)),
    )
    return buf.getvalue()


def _intrinsics(v: np.ndarray) -> Intrinsics:
    return Intrinsics(
        fx=float(v[0]),
        fy=float(v[1]),
        cx=float(v[2]),
        cy=float(v[3]),
        width=int(v[4]),
        height=int(v[5]),
    )


def frame_identity(payload: bytes) -> tuple[int, str]:
    """(domain, instance) of the twin that rendered the ``GET /frame`` bytes ((-1, "") if none)."""
    with np.load(io.BytesIO(payload), allow_pickle=False) as z:
        if "instance" not in z.files:
            return -1, ""
        return int(z["domain"]), str(z["instance"])


def decode_frame(payload: bytes) -> Frame:
    """The :class:`Frame` in ``GET /frame`` bytes (``base_T_cam`` set when Frame has it)."""
    with np.load(io.BytesIO(payload), allow_pickle=False) as z:
        kwargs: dict[str, Any] = {
            "camera": str(z["camera"]),
            "rgb": z["rgb"],
            "depth": z["depth"],
            "intrinsics": _intrinsics(z["intrinsics"]),
            "world_T_cam": z["world_T_cam"],
            "time": float(z["time"]),
        }
        if "base_T_cam" in {f.name for f in dataclasses.fields(Frame)}:
            kwargs["base_T_cam"] = z["base_T_cam"]
    return Frame(**kwargs)


class FrameServer:
    """Renders the twin's cameras at the true pose on request (one rendering thread)."""

    def __init__(self, twin, *, port: int = 0) -> None:
        self.twin = twin
        self.port = port
        self._httpd: HTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._data = None

    def render(self, camera: str, depth: bool) -> bytes:
        """Render ``camera`` from a snapshot of the simulation (call on the server thread)."""
        import mujoco

        world = self.twin.world
        if self._data is None:
            self._data = mujoco.MjData(world.model)
        qpos, pose, t = self.twin.snapshot()
        d = self._data
        d.qpos[:] = qpos
        d.time = t
        mujoco.mj_kinematics(world.model, d)
        mujoco.mj_comPos(world.model, d)
        mujoco.mj_camlight(world.model, d)
        frame = world.sensors.render(d, camera, depth=depth)
        world_T_base = world_T_base_from_pose2d(*pose)
        world_T_base[2, 3] = float(getattr(self.twin.plant, "floor_z", 0.0))
        return encode_frame(
            frame,
            invert_transform(world_T_base) @ frame.world_T_cam,
            domain=int(self.twin.config.domain),
            instance=str(self.twin.instance),
        )

    def start(self) -> str:
        """Bind 127.0.0.1 and serve in a thread; returns the base URL."""
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args) -> None:  # quiet
                pass

            def _send(self, code: int, body: bytes, ctype: str) -> None:
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _fault(self, q) -> None:
                try:
                    fsm = int(q["fsm"][0]) if "fsm" in q else None
                    motor = int(q["motor"][0]) if "motor" in q else None
                    word = int(q.get("word", ["1"])[0])
                    server.twin.inject(fsm=fsm, motor=motor, word=word)
                except ValueError as exc:
                    msg = f"bad fault {exc}; valid: fsm=ID or motor=0..28&word=N"
                    return self._send(400, msg.encode(), "text/plain")
                return self._send(200, b'{"ok": true}', "application/json")

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                url = urllib.parse.urlparse(self.path)
                q = urllib.parse.parse_qs(url.query)
                names = list(server.twin.world.sensors.names)
                camera = q.get("camera", [""])[0]
                if url.path == "/cameras":
                    body = json.dumps({"cameras": names}).encode()
                    return self._send(200, body, "application/json")
                if url.path == "/identity":
                    body = json.dumps(server.twin.identity()).encode()
                    return self._send(200, body, "application/json")
                if url.path == "/fault":
                    return self._fault(q)
                if url.path not in ("/frame", "/intrinsics"):
                    msg = (
                        f"unknown path {url.path!r}; valid: /identity /cameras /intrinsics "
                        "/frame /fault"
                    )
                    return self._send(404, msg.encode(), "text/plain")
                if camera not in names:
                    msg = f"unknown camera {camera!r}; known cameras: {', '.join(names)}"
                    return self._send(404, msg.encode(), "text/plain")
                if url.path == "/intrinsics":
                    k = server.twin.world.sensors.cameras[camera].intrinsics
                    return self._send(200, json.dumps(k.as_dict()).encode(), "application/json")
                depth = q.get("depth", ["1"])[0] not in ("0", "false", "no")
                try:
                    body = server.render(camera, depth)
                except Exception as exc:  # one line back to the client; keep serving
                    msg = f"rendering {camera} failed: {type(exc).__name__}: {exc}"
                    return self._send(500, msg.encode(), "text/plain")
                return self._send(200, body, "application/octet-stream")

        try:
            self._httpd = HTTPServer((HOST, self.port), Handler)
        except OSError as exc:
            raise FrameTransportError(
                f"cannot serve frames on {HOST}:{self.port} ({exc.strerror or exc}); give another "
                "--frames-port (0: any free port)"
            ) from None
        self.port = int(self._httpd.server_address[1])
        warm = threading.Event()
        self._thread = threading.Thread(
            target=self._serve, args=(warm,), name="twin_frames", daemon=True
        )
        self._thread.start()
        warm.wait(120.0)
        return f"http://{HOST}:{self.port}"

    def _serve(self, warm: threading.Event) -> None:
        # the first render makes the GL context (hundreds of ms): do it before serving, on the
        # thread that keeps the context, so no request (and no odometry) waits for it
        try:
            for camera in self.twin.world.sensors.names:
                self.render(camera, True)
        finally:
            warm.set()
        self._httpd.serve_forever()

    def close(self) -> None:
        """Stop serving."""
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None


class TwinFrames:
    """Frame source over a twin's frame server (``deploy --camera twin``).

    ``url``: the twin's ``frames_url`` (``http://127.0.0.1:PORT``); ``timeout``: seconds per
    request. Intrinsics are asked once per camera and kept.
    """

    def __init__(self, url: str, *, timeout: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.timeout = timeout
        self._k: dict[str, Intrinsics] = {}
        self._cameras: tuple[str, ...] | None = None
        #: (domain, instance) every frame must carry (set by :meth:`bind`); None: not checked.
        self.expected: tuple[int, str] | None = None

    def _get(self, path: str, **query: Any) -> bytes:
        full = f"{self.url}{path}?{urllib.parse.urlencode(query)}" if query else self.url + path
        try:
            with urllib.request.urlopen(full, timeout=self.timeout) as resp:  # noqa: S310
                return resp.read()
        except urllib.error.HTTPError as exc:
            text = exc.read().decode(errors="replace").strip()
            raise FrameTransportError(f"twin frames {path}: {text or exc}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise FrameTransportError(
                f"twin frame server {self.url} unreachable ({exc}); is the twin running?"
            ) from None

    @property
    def cameras(self) -> tuple[str, ...]:
        """Cameras the twin renders (asked once)."""
        if self._cameras is None:
            self._cameras = tuple(json.loads(self._get("/cameras"))["cameras"])
        return self._cameras

    def intrinsics(self, camera: str) -> Intrinsics:
        """Intrinsics (pixels) of ``camera``."""
        if camera not in self._k:
            self._k[camera] = Intrinsics(**json.loads(self._get("/intrinsics", camera=camera)))
        return self._k[camera]

    def identity(self) -> dict[str, Any]:
        """The twin's identity (``GET /identity``: domain, interface, participant, instance)."""
        return json.loads(self._get("/identity"))

    def bind(self, domain: int, instance: str) -> None:
        """From now on every frame must come from the twin ``instance`` on ``domain``."""
        self.expected = (int(domain), str(instance))

    def frame(self, camera: str, *, depth: bool = True) -> Frame:
        """A frame of ``camera`` rendered now at the twin's true pose (from the bound twin)."""
        payload = self._get("/frame", camera=camera, depth=int(bool(depth)))
        if self.expected is not None:
            got = frame_identity(payload)
            if got != self.expected:
                raise FrameIdentityError(
                    f"a frame from {self.url} came from twin {got[1] or '?'} on domain {got[0]}, "
                    f"not the commanded twin {self.expected[1]} on domain {self.expected[0]} "
                    "(the twin restarted, or another one answers there)"
                )
        return decode_frame(payload)

    def close(self) -> None:
        """Nothing to free (HTTP requests are one-shot)."""


__all__ = [
    "FrameIdentityError",
    "FrameServer",
    "FrameTransportError",
    "TwinFrames",
    "decode_frame",
    "encode_frame",
    "frame_identity",
]
