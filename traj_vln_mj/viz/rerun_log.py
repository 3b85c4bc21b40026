"""``episode.rrd``: a Rerun recording of one episode, to scrub through in 3D (``rerun FILE``).

Needs the ``viz`` extra (``pip install -e ".[viz]"``); :func:`require_rerun` imports it lazily and
says so in one line when it is missing. :class:`EpisodeRecording` notes the robot's cameras at
every planner call (``on_call``, pass it as the episode's ``on_call``) and writes the recording
when the episode is over (:meth:`EpisodeRecording.finish`), to a temporary file renamed into
place, so a failed run leaves no half-written ``episode.rrd``.

Timelines: ``sim_time`` (simulated seconds) and ``call`` (planner call index). Entity paths (world
frame z up, metres; camera entities use the OpenCV optical frame, x right, y down, z forward):

==================================  ============================================================
``world/scene``                     the scene mesh, static (or ``world/scene/walkable_map``: the
                                    walkable map as a textured floor plane when the mesh has
                                    more than :data:`MESH_FACE_LIMIT` triangles)
``world/objects``                   labelled object boxes, static
``world/paths/reference``           the reference path, static
``world/paths/executed``            the executed (true) base path, static
``world/start``, ``world/goal``     start and goal points; ``world/goal/success_circle`` the
                                    3 m success circle, static
``world/robot``                     the TRUE base pose on ``sim_time`` (every control period)
``world/robot/neck_camera``         forward camera: true ``base_T_cam`` and pinhole per call;
                                    ``.../image`` the forward view the planner saw (JPEG)
``world/head_camera``               down-looking camera, true pose per look-down; ``.../rgb``
                                    (JPEG), ``.../depth`` (16-bit PNG, millimetres),
                                    ``.../pixels`` the parsed trajectory, ``.../skipped`` the
                                    pixels without valid depth (labelled why)
``world/head_camera_believed``      the head camera where the robot BELIEVES it is (only with
                                    believed mounts)
``world/waypoints/robot``           waypoints as the robot deprojected them (believed mounts,
                                    odometry frame) per look-down
``world/waypoints/true``            the same pixels deprojected with the true camera (only when
                                    they differ by more than 5 mm)
``planner/stage1``, ``planner/stage2``  the raw answers per call (text documents)
``planner/calls``                   one log line per call: answer -> what was executed
``episode``                         the instruction, the termination and the measures, static
``control/commanded/{vx,vy,wz}``    the twist sent each control period (m/s, rad/s, base frame)
``control/achieved/{vx,vy,wz}``     the base velocity achieved (finite differences of the true
                                    poses, base frame)
``events``                          each control period in collision and each fall, at its
                                    time, as warning / error lines
==================================  ============================================================

Size: RGB as JPEG (quality :data:`JPEG_QUALITY`), depth as 16-bit PNG, the mesh once (static);
textures go in when all of them take at most :data:`TEXTURE_BYTES_LIMIT`, else each part gets its
texture's mean colour.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from traj_vln_mj.atomic import atomic_write_with
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import deproject_pixels, world_T_base_from_pose2d, yaw_to_quat_xyzw
from traj_vln_mj.image_io import encode_png
from traj_vln_mj.metrics import SUCCESS_DISTANCE

#: Install hint named by the one-line error when the Rerun SDK is missing.
INSTALL_HINT = 'pip install -e ".[viz]"'
#: Scenes with more triangles than this are shown as their walkable map on a floor plane.
MESH_FACE_LIMIT = 300_000
#: Mesh textures are logged when all of them together take at most this many bytes (raw RGB).
TEXTURE_BYTES_LIMIT = 4_000_000
JPEG_QUALITY = 80
#: True and believed deprojections closer than this (m) are logged once.
SAME_POINT_M = 0.005
FORWARD_CAMERA = "neck"
DOWN_CAMERA = "head"


def require_rerun():
    """The ``rerun`` module, or a :class:`ConfigError` naming the extra to install."""
    try:
        import rerun
    except ImportError:
        raise ConfigError(
            f"--rerun needs the Rerun SDK, which is not installed: {INSTALL_HINT}"
        ) from None
    return rerun


def _jpeg(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), [1, JPEG_QUALITY]
    )
    if not ok:  # pragma: no cover - encoding a uint8 image does not fail
        raise ConfigError("could not JPEG-encode an image for the Rerun recording")
    return buf.tobytes()


def depth_png_mm(depth_m: np.ndarray) -> bytes:
    """16-bit PNG of a depth image in millimetres (missing depth, NaN or <= 0, as 0)."""
    d = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0)
    return encode_png(np.clip(np.round(d * 1000.0), 0, 65535).astype(np.uint16))


def achieved_velocity(poses: np.ndarray) -> np.ndarray:
    """(M, 4) time, vx, vy, wz (base frame, m/s and rad/s) from (N, 4) time, x, y, yaw poses.

    Finite differences between consecutive poses with a positive time step, expressed in the
    base frame at the start of each step; the time is the step's end.
    """
    p = np.asarray(poses, np.float64).reshape(-1, 4)
    if len(p) < 2:
        return np.zeros((0, 4))
    dt = np.diff(p[:, 0])
    keep = dt > 1e-9
    d = np.diff(p[:, 1:], axis=0)[keep]
    dt, yaw0, t1 = dt[keep], p[:-1, 3][keep], p[1:, 0][keep]
    c, s = np.cos(yaw0), np.sin(yaw0)
    vx = (c * d[:, 0] + s * d[:, 1]) / dt
    vy = (-s * d[:, 0] + c * d[:, 1]) / dt
    wz = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2])) / dt
    return np.stack([t1, vx, vy, wz], -1)


class RobotView(NamedTuple):
    """What the recording reads from the robot at each call.

    ``time()``: seconds on the episode's clock (simulated time). ``base_T_cam(camera, mounts)``:
    the optical frame in the base frame from the current joint state, with ``mounts`` (None: the
    true ones). ``mounts``: the true camera mounts (intrinsics). ``floor_z``: height (m) of the
    base frame. ``scene``: the simulated scene, or None on a robot.
    """

    time: Callable[[], float]
    base_T_cam: Callable[[str, dict | None], np.ndarray]
    mounts: dict
    floor_z: float
    scene: Any


@runtime_checkable
class SimulatedWorld(Protocol):
    """What :func:`robot_view` reads of a simulated :class:`traj_vln_mj.world.World` (the viz
    layer sits below ``world``, so it names the members, not the class)."""

    data: Any
    mounts: dict
    scene: Any

    def base_T_cam(self, camera: str, mounts: dict | None = None) -> np.ndarray:
        """The true optical frame of ``camera`` in the base frame (4x4, metres)."""

    def world_T_base(self) -> np.ndarray:
        """The true base frame in the world (4x4, metres)."""


def robot_view(target: Any) -> RobotView:
    """:class:`RobotView` of a simulated ``World`` (:class:`SimulatedWorld`) or of an
    ``EpisodeIO`` (a robot: its own camera model, mounts and odometry are all the truth it has;
    floor at z = 0)."""
    if isinstance(target, SimulatedWorld):
        return RobotView(
            time=lambda: float(target.data.time),
            base_T_cam=lambda camera, mounts=None: target.base_T_cam(camera, mounts),
            mounts=target.mounts,
            floor_z=float(target.world_T_base()[2, 3]),
            scene=target.scene,
        )
    io = target
    return RobotView(
        time=lambda: float(io.plant.time),
        base_T_cam=lambda camera, mounts=None: io.cameras.base_T_cam(camera, io.plant.body_state()),
        mounts=io.mounts,
        floor_z=0.0,
        scene=io.scene,
    )


class EpisodeRecording:
    """Collects what the loop does not keep (the cameras per call) and writes ``episode.rrd``.

    ``target``: what the episode runs on, a simulated :class:`~traj_vln_mj.world.World` (true
    mounts, ``base_T_cam``, simulated time) or an ``EpisodeIO`` (see :func:`robot_view`).
    ``believed_mounts``: the mounts the robot plans with when they differ from the truth, or None.
    """

    def __init__(self, path: str | Path, target, *, believed_mounts: dict | None = None) -> None:
        self.rr = require_rerun()
        self.path = Path(path)
        self.robot = robot_view(target)
        self.believed = believed_mounts
        self.floor_z = self.robot.floor_z
        self._calls: list[dict[str, Any]] = []

    def on_call(self, record) -> None:
        """Note the call's end time and the true (and believed) camera extrinsics now."""
        note = {
            "t_end": self.robot.time(),
            "neck_base_T_cam": self.robot.base_T_cam(FORWARD_CAMERA, None),
            "head_believed": None,
        }
        if self.believed is not None and DOWN_CAMERA in self.believed:
            note["head_believed"] = self.robot.base_T_cam(DOWN_CAMERA, self.believed)
        self._calls.append(note)

    # -- writing ---------------------------------------------------------------------------------

    def finish(self, result, *, scene=None, path: str | Path | None = None) -> Path:
        """Write the recording of ``result`` (an ``EpisodeResult``) to ``path`` (default
        :attr:`path`); returns the file written."""
        rr = self.rr
        if path is not None:
            self.path = Path(path)
        scene = scene if scene is not None else self.robot.scene

        def save(tmp: Path) -> None:
            # a fresh id per file: the viewer merges recordings that share one
            rec = rr.RecordingStream("traj_vln_mj", recording_id=uuid.uuid4())
            rec.save(str(tmp), default_blueprint=self.blueprint())
            name = "/".join(self.path.resolve().parent.parts[-3:])
            rr.send_recording_name(f"{name}: {result.instruction}"[:200], recording=rec)
            rr.set_log_time_enabled(False, recording=rec)
            rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            if scene is not None:
                self._log_scene(rec, scene)
            self._log_paths(rec, result)
            self._log_robot(rec, result)
            self._log_calls(rec, result)
            self._log_control(rec, result)
            self._log_summary(rec, result)
            rec.flush()
            rec.disconnect()

        return atomic_write_with(self.path, save)  # the umask's mode, like the run's other files

    def blueprint(self):
        """The viewer layout: the 3D world, the planner's two views, the twists, the text."""
        import rerun.blueprint as rrb

        down = rrb.Spatial2DView(
            name="down view: RGB, parsed pixels, skipped pixels",
            origin="/world/head_camera",
            contents=["$origin/rgb", "$origin/pixels", "$origin/skipped"],
        )
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(name="world", origin="/world"),
                rrb.Vertical(
                    rrb.Horizontal(
                        rrb.Spatial2DView(
                            name="forward view (the planner's)", origin="/world/robot/neck_camera"
                        ),
                        down,
                    ),
                    rrb.TimeSeriesView(name="twist: commanded vs achieved", origin="/control"),
                    rrb.Tabs(
                        rrb.TextLogView(name="calls and events", origin="/"),
                        rrb.TextDocumentView(name="episode", origin="/episode"),
                        rrb.TextDocumentView(name="stage 1", origin="/planner/stage1"),
                        rrb.TextDocumentView(name="stage 2", origin="/planner/stage2"),
                        rrb.Spatial2DView(name="down depth", origin="/world/head_camera/depth"),
                    ),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=False,
        )

    def _log_scene(self, rec, scene) -> None:
        rr = self.rr
        mesh = scene.mesh
        if mesh.n_faces <= MESH_FACE_LIMIT:
            textures = sum(p.texture.nbytes for p in mesh.parts if p.texture is not None)
            with_textures = textures <= TEXTURE_BYTES_LIMIT
            for k, part in enumerate(mesh.parts):
                rgba = np.asarray(part.rgba, np.float32)
                kwargs: dict[str, Any] = {}
                if part.texture is not None and part.texcoords is not None and with_textures:
                    kwargs["albedo_texture"] = part.texture
                    kwargs["vertex_texcoords"] = part.texcoords
                elif part.texture is not None:
                    mean = part.texture[::8, ::8].reshape(-1, 3).mean(0)  # its mean colour
                    rgba = rgba * np.r_[mean / 255.0, 1.0]
                rec.log(
                    f"world/scene/part{k}",
                    rr.Mesh3D(
                        vertex_positions=part.vertices,
                        triangle_indices=part.faces,
                        albedo_factor=np.clip(rgba, 0, 1),
                        **kwargs,
                    ),
                    static=True,
                )
        else:
            self._log_walkable_plane(rec, scene)
        if scene.objects:
            rec.log(
                "world/objects",
                rr.Boxes3D(
                    centers=[o.position for o in scene.objects],
                    sizes=[o.extent for o in scene.objects],
                    labels=[o.label for o in scene.objects],
                    colors=[(255, 170, 40)],
                ),
                static=True,
            )

    def _log_walkable_plane(self, rec, scene) -> None:
        """The walkable map (``WalkableGrid.to_image``) as a textured quad on the floor."""
        rr = self.rr
        grid = scene.walkable
        img = grid.to_image()
        h, w = grid.shape
        r = grid.resolution
        x0, y0 = grid.origin - r / 2
        x1, y1 = x0 + w * r, y0 + h * r
        z = self.floor_z + 0.005
        rec.log(
            "world/scene/walkable_map",
            rr.Mesh3D(
                vertex_positions=[[x0, y1, z], [x1, y1, z], [x1, y0, z], [x0, y0, z]],
                triangle_indices=[[0, 1, 2], [0, 2, 3]],
                vertex_texcoords=[[0, 0], [1, 0], [1, 1], [0, 1]],  # image row 0 = north (+y)
                albedo_texture=img,
            ),
            static=True,
        )

    def _log_paths(self, rec, result) -> None:
        rr = self.rr
        z = self.floor_z + 0.02
        poses = np.asarray(result.poses, np.float64).reshape(-1, 4)
        if len(poses):
            executed = np.c_[poses[:, 1:3], np.full(len(poses), z)]
            rec.log(
                "world/paths/executed",
                rr.LineStrips3D([executed], colors=[(230, 30, 30)], radii=0.02),
                static=True,
            )
            rec.log(
                "world/start",
                rr.Points3D([executed[0]], colors=[(30, 200, 30)], radii=0.08, labels=["start"]),
                static=True,
            )
        if result.reference_path is not None and len(result.reference_path) > 1:
            ref = np.asarray(result.reference_path, np.float64)[:, :2]
            rec.log(
                "world/paths/reference",
                rr.LineStrips3D(
                    [np.c_[ref, np.full(len(ref), z)]], colors=[(40, 90, 255)], radii=0.02
                ),
                static=True,
            )
        if result.goal is not None:
            g = np.asarray(result.goal, np.float64)[:2]
            rec.log(
                "world/goal",
                rr.Points3D([[g[0], g[1], z]], colors=[(250, 210, 0)], radii=0.1, labels=["goal"]),
                static=True,
            )
            a = np.linspace(0, 2 * math.pi, 97)
            circle = np.c_[
                g[0] + SUCCESS_DISTANCE * np.cos(a),
                g[1] + SUCCESS_DISTANCE * np.sin(a),
                np.full(len(a), z),
            ]
            rec.log(
                "world/goal/success_circle",
                rr.LineStrips3D([circle], colors=[(250, 210, 0)], radii=0.01),
                static=True,
            )

    def _log_robot(self, rec, result) -> None:
        """The true base pose every control period, and a G1-sized box on it."""
        rr = self.rr
        poses = np.asarray(result.poses, np.float64).reshape(-1, 4)
        if len(poses) == 0:
            return
        rec.log(
            "world/robot/body",
            rr.Boxes3D(
                centers=[[0, 0, 0.66]], half_sizes=[[0.12, 0.2, 0.66]], colors=[(90, 90, 90)]
            ),
            static=True,
        )
        rec.send_columns(
            "world/robot",
            indexes=[rr.TimeColumn("sim_time", duration=poses[:, 0])],
            columns=rr.Transform3D.columns(
                translation=np.c_[poses[:, 1:3], np.full(len(poses), self.floor_z)],
                quaternion=yaw_to_quat_xyzw(poses[:, 3]),
            ),
        )

    def _pose_at(self, poses: np.ndarray, t: float) -> np.ndarray:
        """The true base pose (x, y, yaw) last logged at or before simulated time ``t``."""
        i = int(np.searchsorted(poses[:, 0], t + 1e-9, side="right")) - 1
        return poses[max(i, 0), 1:]

    def _log_calls(self, rec, result) -> None:
        rr = self.rr
        poses = np.asarray(result.poses, np.float64).reshape(-1, 4)
        t_start = float(poses[0, 0]) if len(poses) else 0.0
        mounts = self.robot.mounts
        for i, record in enumerate(result.calls):
            note = self._calls[i] if i < len(self._calls) else None
            rec.set_time("call", sequence=record.index)
            rec.set_time("sim_time", duration=t_start)
            answer = (record.stage1_text or "").strip()
            if record.stage2_text:
                answer += " | " + record.stage2_text.strip()
            rec.log("planner/stage1", rr.TextDocument(record.stage1_text or ""))
            if record.stage2_text is not None:
                rec.log("planner/stage2", rr.TextDocument(record.stage2_text))
            level = rr.TextLogLevel.WARN if record.error else rr.TextLogLevel.INFO
            line = f"call {record.index}: {answer!r} -> {record.executed}"
            if record.skipped_pixels:
                line += f" ({record.skipped_pixels} pixels skipped: no valid depth under them)"
            if record.error:
                line += f" (error: {record.error})"
            rec.log("planner/calls", rr.TextLog(line, level=level))
            req1 = record.stage1_request
            if req1 is not None and note is not None:
                img = np.asarray(req1.current)
                k = mounts[FORWARD_CAMERA].intrinsics.scaled(img.shape[1], img.shape[0])
                # the joint state when the view was rendered: the previous call's end
                base_T_cam = (self._calls[i - 1] if i > 0 else note)["neck_base_T_cam"]
                rec.log(
                    "world/robot/neck_camera",
                    rr.Transform3D(translation=base_T_cam[:3, 3], mat3x3=base_T_cam[:3, :3]),
                    rr.Pinhole(
                        focal_length=[k.fx, k.fy],
                        principal_point=[k.cx, k.cy],
                        resolution=[k.width, k.height],
                        image_plane_distance=0.3,
                    ),
                )
                rec.log(
                    "world/robot/neck_camera/image",
                    rr.EncodedImage(contents=_jpeg(img), media_type="image/jpeg"),
                )
            if record.down_frame is not None:
                self._log_down(rec, record, note, poses)
            self._log_call_times(rec, record)
            if note is not None:
                t_start = note["t_end"]
        for t in result.collision_times:  # one event per control period in collision
            rec.set_time("sim_time", duration=t)
            rec.log("events", rr.TextLog("collision", level=rr.TextLogLevel.WARN))
        for t in result.fall_times:
            rec.set_time("sim_time", duration=t)
            rec.log("events", rr.TextLog("the robot fell", level=rr.TextLogLevel.ERROR))
        for t in getattr(result, "contact_times", ()):  # --guard off: each contact's onset
            rec.set_time("sim_time", duration=t)
            rec.log("events", rr.TextLog("contact", level=rr.TextLogLevel.WARN))
        rec.set_time("sim_time", duration=t_start)
        rec.log("events", rr.TextLog(f"episode ended: {result.termination}"))

    #: A call's times (episode.json's names) and what each marks, logged as timing events.
    _CALL_TIMES = (
        ("capture_time_s", "forward capture"),
        ("down_capture_time_s", "down capture"),
        ("answer_time_s", "answer arrives"),
        ("execution_start_s", "execution starts"),
        ("execution_end_s", "execution ends (settled)"),
    )

    def _log_call_times(self, rec, record) -> None:
        """One ``timing`` event at each of the call's times (capture, answer, execution)."""
        rr = self.rr
        latency = sum(e.get("latency_s", 0.0) for e in getattr(record, "latency", ()) or ())
        for key, what in self._CALL_TIMES:
            t = getattr(record, key, None)
            if t is None:
                continue
            rec.set_time("sim_time", duration=float(t))
            line = f"call {record.index}: {what}"
            if key == "answer_time_s":
                line += f" (latency {latency:.2f} s)"
            rec.log("timing", rr.TextLog(line))

    def _log_down(self, rec, record, note, poses) -> None:
        rr = self.rr
        down = record.down_frame
        rec.set_time("sim_time", duration=float(down.time))
        k = down.intrinsics
        pinhole = rr.Pinhole(
            focal_length=[k.fx, k.fy],
            principal_point=[k.cx, k.cy],
            resolution=[k.width, k.height],
            image_plane_distance=0.3,
        )
        world_T_cam = np.asarray(down.world_T_cam, np.float64)
        rec.log(
            "world/head_camera",
            rr.Transform3D(translation=world_T_cam[:3, 3], mat3x3=world_T_cam[:3, :3]),
            pinhole,
        )
        rec.log(
            "world/head_camera/rgb",
            rr.EncodedImage(contents=_jpeg(down.rgb), media_type="image/jpeg"),
        )
        rec.log(
            "world/head_camera/depth",
            rr.EncodedDepthImage(
                blob=depth_png_mm(down.depth), media_type="image/png", meter=1000.0
            ),
        )
        believed_base_T_cam = (
            np.asarray(record.base_T_cam, np.float64)
            if getattr(record, "base_T_cam", None) is not None and self.believed is not None
            else (note or {}).get("head_believed")
        )
        if believed_base_T_cam is not None:
            x, y, yaw = self._pose_at(poses, float(down.time))
            world_T_believed = (
                world_T_base_from_pose2d(x, y, yaw, self.floor_z) @ believed_base_T_cam
            )
            rec.log(
                "world/head_camera_believed",
                rr.Transform3D(
                    translation=world_T_believed[:3, 3], mat3x3=world_T_believed[:3, :3]
                ),
                pinhole,
            )
        if not record.pixels:
            return
        uv = np.asarray(record.pixels, np.float64).reshape(-1, 2)
        true_world = deproject_pixels(uv, down.depth, k, world_T_cam)
        ok = np.all(np.isfinite(true_world), axis=1)
        strip = np.vstack([[k.width / 2.0, k.height - 1.0], uv[ok]])
        rec.log(
            "world/head_camera/pixels",
            rr.LineStrips2D([strip], colors=[(255, 40, 40)], radii=1.5),
            rr.Points2D(uv[ok], colors=[(255, 220, 0)], radii=4.0),
        )
        if (~ok).any():
            rec.log(
                "world/head_camera/skipped",
                rr.Points2D(
                    uv[~ok],
                    colors=[(255, 0, 255)],
                    radii=5.0,
                    labels=["no valid depth"] * int((~ok).sum()),
                ),
            )
        robot = np.asarray(record.waypoints_world or [], np.float64).reshape(-1, 3)
        if len(robot):
            rec.log(
                "world/waypoints/robot",
                rr.Points3D(robot, colors=[(255, 220, 0)], radii=0.04),
                rr.LineStrips3D([robot], colors=[(255, 150, 0)], radii=0.01),
            )
        true_ok = true_world[ok]
        if len(true_ok) and (
            len(true_ok) != len(robot)
            or float(np.max(np.linalg.norm(true_ok - robot, axis=1))) > SAME_POINT_M
        ):
            rec.log(
                "world/waypoints/true",
                rr.Points3D(true_ok, colors=[(40, 220, 255)], radii=0.04),
                rr.LineStrips3D([true_ok], colors=[(40, 180, 255)], radii=0.01),
            )

    def _log_summary(self, rec, result) -> None:
        """The instruction and the outcome (termination, measures) as static text."""
        rr = self.rr
        lines = [f"**instruction**: {result.instruction}", f"**termination**: {result.termination}"]
        metrics = getattr(result, "metrics", None)
        if metrics is not None:
            lines += [
                f"- {k}: {v:.3f}" if isinstance(v, float) else f"- {k}: {v}"
                for k, v in metrics.as_dict().items()
            ]
        rec.log(
            "episode",
            rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )

    def _log_control(self, rec, result) -> None:
        rr = self.rr
        twists = getattr(result, "twists", None)
        if twists is not None and len(twists):
            tw = np.asarray(twists, np.float64).reshape(-1, 4)
            for j, name in enumerate(("vx", "vy", "wz"), start=1):
                rec.send_columns(
                    f"control/commanded/{name}",
                    indexes=[rr.TimeColumn("sim_time", duration=tw[:, 0])],
                    columns=rr.Scalars.columns(scalars=tw[:, j]),
                )
        vel = achieved_velocity(result.poses)
        if len(vel):
            for j, name in enumerate(("vx", "vy", "wz"), start=1):
                rec.send_columns(
                    f"control/achieved/{name}",
                    indexes=[rr.TimeColumn("sim_time", duration=vel[:, 0])],
                    columns=rr.Scalars.columns(scalars=vel[:, j]),
                )
