"""The G1 as a MuJoCo model: build its MjSpec with the camera mounts, add it to a scene, pose it.

:func:`robot_spec` loads a G1 MJCF (the bundled one or any other with the official body names,
e.g. MuJoCo Menagerie's mesh model) and adds, per :class:`CameraMount` ``<name>``:

- a camera ``<name>`` on the mount's parent body, posed as the mount's MuJoCo camera frame
  (``mjcam``: looks along -z, y up) and rendering the mount's intrinsics exactly (see below);
- a site ``<name>_cam`` on the same body whose frame IS the OpenCV optical frame (``cam``: z
  forward, x right, y down). Pinocchio reads sites as frames, so this is what
  :class:`traj_vln_mj.robot.PinocchioCameras` uses.

Intrinsics are rendered with MuJoCo's camera sensor model (``resolution``, ``sensorsize``,
``focalpixel``, ``principalpixel``), so fx != fy and an off-centre principal point render truly.
MuJoCo's ``principalpixel`` is the offset of the image centre from the principal point:
``principalpixel = ((W - 1) / 2 - cx, (H - 1) / 2 - cy)`` in OpenCV pixel-centre coordinates
(checked by rendering a marker, ``tests/test_robot_render.py``).

Poses written into the spec are rounded to 6 significant digits, the precision of MuJoCo's XML
writer (``%g``), and the whole robot spec is passed once through its XML text: MuJoCo and pinocchio
(which reads ``spec.to_xml()``) then see bit-identical numbers. The rounding moves a mount by well
under a micrometre / microradian.
"""

# ruff: noqa: N802, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import contextlib
import math
import re
import warnings
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import mujoco
import numpy as np

from traj_vln_mj.errors import ConfigError, RobotModelError, UnknownNameError
from traj_vln_mj.geometry import (
    MJCAM_T_CAM,
    invert_transform,
    make_transform,
    matrix_to_quat_wxyz,
    world_T_base_from_body,
    yaw_to_quat_wxyz,
)
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.robot.body_state import BodyState, roll_pitch_in_yaw_frame
from traj_vln_mj.robot.constants import G1, camera_site_name
from traj_vln_mj.robot.mounts import CameraMount, believed_intrinsics

#: The G1 MJCF this project writes (simple geoms, official kinematics).
DEFAULT_ROBOT_XML = shipped_dir("assets") / "g1" / "g1_29dof.xml"

#: Nominal pixel pitch (m) of the MuJoCo camera sensor; only ratios matter to the render.
SENSOR_PIXEL_PITCH_M = 1e-6

_SITE_SIZE = 0.005
_SITE_GROUP = 5


def _g6(values: Iterable[float]) -> list[float]:
    """Round to what MuJoCo's XML writer keeps (``%g``: 6 significant digits)."""
    return [float(f"{float(v):g}") for v in values]


def _resolve_xml(robot_xml: str | Path | None) -> Path:
    path = Path(robot_xml) if robot_xml is not None else DEFAULT_ROBOT_XML
    if not path.is_file():
        raise RobotModelError(f"robot MJCF {path} does not exist (give a path to a G1 MJCF file)")
    return path.resolve()


def _load_spec(path: Path) -> mujoco.MjSpec:
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as err:  # mujoco raises ValueError with the parser's message
        raise RobotModelError(f"robot MJCF {path} does not load: {err}") from None
    # Absolute asset folders, so the spec still finds its meshes from a scene or a temp file.
    for attr in ("meshdir", "texturedir"):
        folder = getattr(spec, attr)
        if folder and not Path(folder).is_absolute():
            setattr(spec, attr, str(path.parent / folder))
        elif not folder:
            setattr(spec, attr, str(path.parent))
    return spec


def body_names(spec: mujoco.MjSpec) -> list[str]:
    """Names of the spec's bodies (excluding the world)."""
    return [b.name for b in spec.bodies if b.name and b.name != "world"]


def check_robot_spec(spec: mujoco.MjSpec, source: str = "<spec>") -> None:
    """Raise :class:`RobotModelError` listing every G1 body / joint the spec lacks.

    Needed: the 30 bodies of :attr:`G1.BODY_NAMES`, the 29 joints of :attr:`G1.JOINT_NAMES` and a
    free joint on ``pelvis``.
    """
    missing_bodies = [b for b in G1.BODY_NAMES if spec.body(b) is None]
    joints = {j.name for j in spec.joints}
    missing_joints = [j for j in G1.JOINT_NAMES if j not in joints]
    problems = []
    if missing_bodies:
        problems.append(f"missing bodies: {', '.join(missing_bodies)}")
    if missing_joints:
        problems.append(f"missing joints: {', '.join(missing_joints)}")
    pelvis = spec.body(G1.ROOT_BODY)
    if pelvis is not None and not any(j.type == mujoco.mjtJoint.mjJNT_FREE for j in pelvis.joints):
        problems.append(f"body {G1.ROOT_BODY!r} has no free joint")
    if problems:
        raise RobotModelError(
            f"robot MJCF {source} is not a 29-DoF G1 with the official names: "
            + "; ".join(problems)
        )


def _add_mount(spec: mujoco.MjSpec, mount: CameraMount) -> None:
    body = spec.body(mount.parent)
    if body is None:
        raise ConfigError(
            f"{mount.source or '<mount>'}: cameras.{mount.name}.parent: unknown body "
            f"{mount.parent!r} of the robot; bodies: {', '.join(body_names(spec))}"
        )
    site_name = camera_site_name(mount.name)
    for kind, name in (("camera", mount.name), ("site", site_name)):
        if getattr(spec, kind)(name) is not None:
            raise RobotModelError(
                f"the robot MJCF already has a {kind} named {name!r}; rename camera "
                f"{mount.name!r} in {mount.source or 'the mounts'}"
            )
    parent_T_cam = mount.parent_T_cam
    pos = _g6(parent_T_cam[:3, 3])
    quat_cam = np.array(_g6(matrix_to_quat_wxyz(parent_T_cam[:3, :3])))
    # mjcam = cam rotated by pi about x: q_mjcam = q_cam * (0, 1, 0, 0), an exact permutation.
    w, x, y, z = quat_cam
    quat_mjcam = [-x, w, z, -y]
    body.add_site(
        name=site_name,
        pos=pos,
        quat=list(quat_cam),
        size=[_SITE_SIZE, 0.0, 0.0],
        group=_SITE_GROUP,
    )
    k = mount.intrinsics
    cam = body.add_camera(name=mount.name, pos=pos, quat=quat_mjcam)
    cam.fovy = k.fovy_deg
    cam.resolution = [k.width, k.height]
    cam.sensor_size = [k.width * SENSOR_PIXEL_PITCH_M, k.height * SENSOR_PIXEL_PITCH_M]
    cam.focal_pixel = _g6([k.fx, k.fy])
    cam.principal_pixel = _g6([(k.width - 1) / 2.0 - k.cx, (k.height - 1) / 2.0 - k.cy])


def robot_spec(
    mounts: Mapping[str, CameraMount], robot_xml: str | Path | None = None
) -> mujoco.MjSpec:
    """MjSpec of the G1 with, per mount, a camera ``<name>`` and an optical-frame site.

    The site is named ``<name>_cam`` and its frame is the camera's OpenCV optical frame.

    ``robot_xml``: another G1 MJCF by path (default: the bundled ``assets/g1/g1_29dof.xml``); it
    must have the official body and joint names (:class:`RobotModelError` lists what is missing).
    A mount whose parent body is not in the model raises :class:`ConfigError` listing the bodies.
    """
    path = _resolve_xml(robot_xml)
    spec = _load_spec(path)
    check_robot_spec(spec, str(path))
    for mount in mounts.values():
        _add_mount(spec, mount)
    # One pass through the XML text: what MuJoCo compiles is exactly what pinocchio will read.
    try:
        canonical = mujoco.MjSpec.from_string(spec.to_xml())
    except Exception as err:
        raise RobotModelError(f"robot MJCF {path} does not survive MjSpec.to_xml: {err}") from None
    canonical.meshdir, canonical.texturedir = spec.meshdir, spec.texturedir
    # to_xml writes <size nkey=...>, which conflicts with a scene's default when attached.
    canonical.nkey = spec.nkey
    return canonical


# Every compile of a scene holding the unprefixed robot repeats MuJoCo's warning that an empty
# attach prefix "may prevent the model from being saved correctly" (names are unique here, and
# MjSpec.to_xml of such a scene loads back); this one message is silenced for the package.
warnings.filterwarnings(
    "ignore", message="Attaching a spec with an empty prefix", category=UserWarning
)

#: MuJoCo warnings that attaching the robot raises by design (empty prefix; the robot's keyframe
#: and model-level settings differing from the scene's).
_ATTACH_WARNINGS = ("empty prefix", "Attach conflict")


@contextlib.contextmanager
def _expected_mujoco_warnings(expected: tuple[str, ...]) -> Iterator[None]:
    """Drop MuJoCo warnings containing one of ``expected``; re-emit others as Python warnings.

    MuJoCo's default handler also appends every warning to ``MUJOCO_LOG.TXT`` in the working
    directory; the handler is replaced for the duration of the block only.
    """
    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if not any(e in message for e in expected):
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=3)

    mujoco.set_mju_user_warning(handler)
    try:
        with warnings.catch_warnings():
            for e in expected:
                warnings.filterwarnings("ignore", message=f".*{re.escape(e)}.*")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def attach_robot(
    world_spec: mujoco.MjSpec,
    mounts: Mapping[str, CameraMount],
    robot_xml: str | Path | None = None,
    *,
    prefix: str = "",
) -> mujoco.MjsFrame:
    """Add the G1 (with its cameras) to a scene's MjSpec, in place, at the world origin.

    Uses ``MjSpec.attach`` into a frame of the world body. With the default ``prefix=""`` every
    name (bodies, joints, cameras ``<name>``, sites ``<name>_cam``, keyframe ``stand``) stays
    unprefixed, so the scene must not already use them; a non-empty prefix is prepended to all
    of the robot's names (then give the same prefix to :class:`RobotState`). Pose the robot with
    :meth:`RobotState.set_base_pose2d`. Returns the frame the robot hangs from.
    """
    robot = robot_spec(mounts, robot_xml)
    clashes = sorted(
        {b.name for b in world_spec.bodies if b.name}
        & {prefix + b.name for b in robot.bodies if b.name and b.name != "world"}
    )
    clashes += sorted(
        {c.name for c in world_spec.cameras} & {prefix + c.name for c in robot.cameras}
    )
    if clashes:
        raise RobotModelError(
            f"the scene already has {', '.join(clashes)}; attach the robot with a prefix"
        )
    frame = world_spec.worldbody.add_frame()
    with _expected_mujoco_warnings(_ATTACH_WARNINGS):
        world_spec.attach(robot, prefix=prefix, frame=frame)
    return frame


# --- the kinematic robot ---------------------------------------------------------------------


def _id(
    model: mujoco.MjModel, obj: mujoco.mjtObj, name: str, kind: str, known: Iterable[str]
) -> int:
    idx = mujoco.mj_name2id(model, obj, name)
    if idx < 0:
        raise UnknownNameError(kind, name, known)
    return idx


def _names(model: mujoco.MjModel, obj: mujoco.mjtObj, count: int) -> list[str]:
    return [mujoco.mj_id2name(model, obj, i) or "" for i in range(count)]


def world_T_body_mujoco(data: mujoco.MjData, body_id: int) -> np.ndarray:
    """4x4 world pose of a body from ``data.xpos`` / ``data.xmat`` (after kinematics)."""
    return make_transform(data.xmat[body_id].reshape(3, 3), data.xpos[body_id])


def write_free_joint(qpos: np.ndarray, adr: int, position, yaw: float) -> None:
    """Write a free joint upright: ``position`` (x, y, z, world m) and heading ``yaw`` (rad).

    The one place the G1's floating base is written (the plants and :class:`RobotState`)."""
    qpos[adr : adr + 3] = position
    qpos[adr + 3 : adr + 7] = yaw_to_quat_wxyz(yaw)


def body_state_mujoco(
    data: mujoco.MjData, free_qadr: int, joint_qadr: Mapping[str, int], floor_z: float = 0.0
) -> BodyState:
    """The :class:`~traj_vln_mj.robot.body_state.BodyState` of a simulated G1 from ``qpos``:
    joint positions by name, the pelvis roll / pitch relative to its yaw frame and its height
    above the floor at ``floor_z`` (m)."""
    q = data.qpos
    world_R_pelvis = np.zeros(9)
    mujoco.mju_quat2Mat(world_R_pelvis, q[free_qadr + 3 : free_qadr + 7])
    roll, pitch = roll_pitch_in_yaw_frame(world_R_pelvis.reshape(3, 3))
    return BodyState(
        joint_positions={name: float(q[a]) for name, a in joint_qadr.items()},
        pelvis_roll=roll,
        pelvis_pitch=pitch,
        pelvis_height=float(q[free_qadr + 2]) - floor_z,
    )


def world_T_cam_mujoco(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """4x4 world pose of a camera's OpenCV optical frame, from ``data.cam_xpos`` / ``cam_xmat``."""
    return make_transform(data.cam_xmat[cam_id].reshape(3, 3), data.cam_xpos[cam_id]) @ MJCAM_T_CAM


class RobotState:
    """Thin stateful wrapper around an MjModel / MjData holding the kinematic G1.

    Ids are looked up once. The wrapper holds a joint pose (the stand pose
    :attr:`G1.STAND_JOINT_POSITIONS` until :meth:`set_joint_positions` changes it) and writes it,
    with the base pose, into ``data.qpos``; every setter then updates the kinematics
    (``mj_kinematics``, ``mj_comPos``, ``mj_camlight``: poses of bodies, sites and cameras, no
    contacts). Construction does not touch ``data``. Cameras are the model's cameras that have an
    optical-frame site ``<name>_cam`` (see :func:`robot_spec`).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, *, prefix: str = "") -> None:
        self.model = model
        self.data = data
        self.prefix = prefix
        self.floor_z = 0.0
        bodies = _names(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
        self._pelvis = _id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + G1.ROOT_BODY, "body", bodies)
        free = [
            j
            for j in range(model.njnt)
            if model.jnt_bodyid[j] == self._pelvis
            and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        ]
        if not free:
            raise RobotModelError(f"body {prefix + G1.ROOT_BODY!r} has no free joint")
        self._free_qadr = int(model.jnt_qposadr[free[0]])
        joints = _names(model, mujoco.mjtObj.mjOBJ_JOINT, model.njnt)
        self._qadr: dict[str, int] = {}
        for name in G1.JOINT_NAMES:
            jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + name, "joint", joints)
            self._qadr[name] = int(model.jnt_qposadr[jid])
        self._q = {name: float(G1.STAND_JOINT_POSITIONS.get(name, 0.0)) for name in G1.JOINT_NAMES}
        self._cams: dict[str, int] = {}
        sites = set(_names(model, mujoco.mjtObj.mjOBJ_SITE, model.nsite))
        for cid, full in enumerate(_names(model, mujoco.mjtObj.mjOBJ_CAMERA, model.ncam)):
            if full.startswith(prefix) and camera_site_name(full) in sites:
                self._cams[full[len(prefix) :]] = cid

    # --- names ---
    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names of the robot's mounted cameras (without prefix), in model order."""
        return tuple(self._cams)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The 29 joint names (without prefix)."""
        return G1.JOINT_NAMES

    def camera_id(self, name: str) -> int:
        """MuJoCo camera id of camera ``name`` (:class:`UnknownNameError` lists the cameras)."""
        if name not in self._cams:
            raise UnknownNameError("camera", name, self._cams)
        return self._cams[name]

    # --- setters ---
    def _update(self) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def _write_joints(self) -> None:
        for name, value in self._q.items():
            self.data.qpos[self._qadr[name]] = value

    def set_base_pose2d(
        self,
        x: float,
        y: float,
        yaw: float,
        *,
        floor_z: float = 0.0,
        pelvis_height: float = G1.STAND_PELVIS_HEIGHT,
    ) -> None:
        """Place the robot upright: pelvis at ``(x, y, floor_z + pelvis_height)`` (m), heading
        ``yaw`` (rad), the held joint pose (stand unless set); then update the kinematics."""
        self.floor_z = float(floor_z)
        write_free_joint(self.data.qpos, self._free_qadr, (x, y, floor_z + pelvis_height), yaw)
        self._write_joints()
        self._update()

    def set_joint_positions(self, positions: Mapping[str, float]) -> None:
        """Set some joints (radians, by official name); the others keep their held values.

        Raises :class:`UnknownNameError` (listing the joints) for a name not among the 29 joints,
        :class:`ConfigError` for a non-finite value. Updates the kinematics.
        """
        for name, value in positions.items():
            if name not in self._qadr:
                raise UnknownNameError("joint", name, G1.JOINT_NAMES)
            if not math.isfinite(float(value)):
                raise ConfigError(f"joint {name}: position {value} is not finite")
        for name, value in positions.items():
            self._q[name] = float(value)
        self._write_joints()
        self._update()

    def joint_positions(self) -> dict[str, float]:
        """The held joint pose, radians by joint name."""
        return dict(self._q)

    def body_state(self) -> BodyState:
        """Joint positions and pelvis attitude / height of the held pose (see
        :func:`body_state_mujoco`)."""
        return body_state_mujoco(self.data, self._free_qadr, self._qadr, self.floor_z)

    # --- poses ---
    def world_T_pelvis(self) -> np.ndarray:
        """4x4 world pose of the pelvis body."""
        return world_T_body_mujoco(self.data, self._pelvis)

    def base_pose2d(self) -> tuple[float, float, float]:
        """Planar base pose ``(x, y, yaw)`` (m, m, rad) under the pelvis."""
        w = self.world_T_base()
        return float(w[0, 3]), float(w[1, 3]), math.atan2(w[1, 0], w[0, 0])

    def world_T_base(self) -> np.ndarray:
        """4x4 base frame: on the floor (``floor_z``) under the pelvis, yaw only."""
        return world_T_base_from_body(self.world_T_pelvis(), self.floor_z)

    def world_T_cam(self, name: str) -> np.ndarray:
        """4x4 world pose of camera ``name``'s optical frame (``cam_xpos/xmat @ MJCAM_T_CAM``)."""
        return world_T_cam_mujoco(self.data, self.camera_id(name))

    def base_T_cam(self, name: str) -> np.ndarray:
        """4x4 TRUE pose of the rendered camera ``name``'s optical frame in the base frame, read
        off MuJoCo's camera (for checks against the truth; the robot's own computation from
        joint states is :meth:`~traj_vln_mj.robot.PinocchioCameras.base_T_cam`)."""
        return invert_transform(self.world_T_base()) @ self.world_T_cam(name)


def stand_qpos(
    model: mujoco.MjModel, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, *, prefix: str = ""
) -> np.ndarray:
    """A copy of ``model.qpos0`` with the robot standing at ``(x, y, yaw)`` on the floor z = 0."""
    data = mujoco.MjData(model)
    RobotState(model, data, prefix=prefix).set_base_pose2d(x, y, yaw)
    return data.qpos.copy()


def check_believed_mounts(
    believed: Mapping[str, CameraMount],
    rendered: Mapping[str, CameraMount],
    *,
    cameras: Iterable[str],
    robot_xml: str | Path | None = None,
) -> None:
    """Validate believed mounts before an episode: one-line :class:`ConfigError` otherwise.

    ``cameras`` (those the robot deprojects with) must be in ``believed``, with the image size of
    the ``rendered`` mount (the frames' size, see :func:`believed_intrinsics`); every parent body
    must exist in the robot model ``robot_xml`` (checked by the same code as the rendered mounts,
    :func:`robot_spec`, so the errors name the same fields).
    """
    source = next((m.source for m in believed.values() if m.source), "<believed mounts>")
    for camera in cameras:
        if camera not in believed:
            raise ConfigError(
                f"{source}: no [cameras.{camera}] table; the robot deprojects the {camera!r} "
                f"camera with it (cameras in the file: {', '.join(believed) or '-'})"
            )
        if camera in rendered:
            believed_intrinsics(believed, camera, rendered[camera].intrinsics)
    robot_spec(believed, robot_xml)


__all__ = [
    "DEFAULT_ROBOT_XML",
    "RobotState",
    "attach_robot",
    "body_state_mujoco",
    "body_names",
    "check_believed_mounts",
    "check_robot_spec",
    "robot_spec",
    "stand_qpos",
]
