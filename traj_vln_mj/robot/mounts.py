"""Camera mounts: where each camera sits on the robot and what it sees (``assets/g1/mounts.toml``).

A mount is written like a URDF fixed joint: ``parent_T_camlink`` from a parent body to the camera's
ROS body frame (``camlink``: x forward, y left, z up), as ``xyz`` (metres) plus ``rpy`` (radians,
URDF convention) or ``quat_wxyz``. The OpenCV optical frame is ``parent_T_camlink @ CAMLINK_T_CAM``
(see :mod:`traj_vln_mj.geometry`). Every error names the file and the field.
"""

# ruff: noqa: N802, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    MJCAM_T_CAM,
    Intrinsics,
    invert_transform,
    make_transform,
    quat_wxyz_to_matrix,
    rpy_to_matrix,
)
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.toml_config import check_keys, read_toml

#: The mounts file shipped with the project.
DEFAULT_MOUNTS_PATH = shipped_dir("assets") / "g1" / "mounts.toml"

#: Default valid depth range (metres) when a mount gives none.
DEFAULT_DEPTH_MIN = 0.1
DEFAULT_DEPTH_MAX = 10.0

_TOP_KEYS = ("cameras",)
_CAMERA_KEYS = (
    "parent",
    "xyz",
    "rpy",
    "quat_wxyz",
    "width",
    "height",
    "fovy_deg",
    "intrinsics",
    "depth_min",
    "depth_max",
    "serial",
)
_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


@dataclass(frozen=True, kw_only=True)
class CameraMount:
    """One camera fixed to a robot body.

    ``parent_T_camlink``: 4x4 pose (metres) of the camera's ROS body frame in the ``parent`` body
    frame. ``intrinsics``: pinhole model of the image, pixels. ``depth_min`` / ``depth_max``: valid
    z-depth range, metres. ``source``: the file it was read from (for error messages), or "".
    ``serial``: the device's serial number (a RealSense's; deploy checks the device it streams
    from against it), or None. ``rpy``: the roll, pitch, yaw the file gave (radians), kept as
    written for :func:`mount_problems`, or None (a quaternion, or built in code).
    """

    name: str
    parent: str
    parent_T_camlink: np.ndarray
    intrinsics: Intrinsics
    depth_min: float = DEFAULT_DEPTH_MIN
    depth_max: float = DEFAULT_DEPTH_MAX
    source: str = ""
    serial: str | None = None
    rpy: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        where = f"{self.source or '<mount>'}: cameras.{self.name}"
        if not _NAME_RE.match(self.name):
            raise ConfigError(
                f"{where}: camera name {self.name!r} must be letters, digits and underscores "
                "(it names a MuJoCo camera)"
            )
        arr = np.array(self.parent_T_camlink, dtype=np.float64)
        if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
            raise ConfigError(f"{where}: parent_T_camlink must be a finite 4x4 transform")
        rot = arr[:3, :3]
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
            raise ConfigError(f"{where}: parent_T_camlink rotation is not a proper rotation")
        arr.setflags(write=False)
        object.__setattr__(self, "parent_T_camlink", arr)
        if self.rpy is not None and not np.allclose(
            rpy_to_matrix(np.asarray(self.rpy, dtype=np.float64)), arr[:3, :3], atol=1e-9
        ):  # a replaced transform: the written angles no longer describe it
            object.__setattr__(self, "rpy", None)
        if not (0.0 < self.depth_min < self.depth_max and math.isfinite(self.depth_max)):
            raise ConfigError(
                f"{where}: need 0 < depth_min < depth_max (metres), got "
                f"depth_min={self.depth_min}, depth_max={self.depth_max}"
            )

    @property
    def parent_T_cam(self) -> np.ndarray:
        """4x4 pose of the OpenCV optical frame in the parent body frame."""
        return self.parent_T_camlink @ CAMLINK_T_CAM

    @property
    def parent_T_mjcam(self) -> np.ndarray:
        """4x4 pose of the MuJoCo camera frame (looks along -z, y up) in the parent body frame."""
        return self.parent_T_cam @ invert_transform(MJCAM_T_CAM)


# --- loading ---------------------------------------------------------------------------------


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _vector(value: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise ConfigError(f"{where}: expected a list of {n} numbers, got {value!r}")
    return np.array([_number(v, f"{where}[{i}]") for i, v in enumerate(value)])


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ConfigError(f"{where}: expected a positive integer number of pixels, got {value!r}")
    return value


def _parse_camera(name: str, table: Any, src: str, bodies: tuple[str, ...] | None) -> CameraMount:
    where = f"{src}: cameras.{name}"
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table [cameras.{name}], got {table!r}")
    if not _NAME_RE.match(name):
        raise ConfigError(f"{where}: camera name {name!r} must be letters, digits and underscores")
    check_keys(table, _CAMERA_KEYS, where)
    for key in ("parent", "xyz", "width", "height"):
        if key not in table:
            raise ConfigError(f"{where}.{key}: missing (required: parent, xyz, width, height)")
    parent = table["parent"]
    if not isinstance(parent, str) or not parent:
        raise ConfigError(f"{where}.parent: expected a body name, got {parent!r}")
    if bodies is not None and parent not in bodies:
        raise ConfigError(
            f"{where}.parent: unknown body {parent!r} of the robot; bodies: {', '.join(bodies)}"
        )
    xyz = _vector(table["xyz"], 3, f"{where}.xyz")
    has_rpy, has_quat = "rpy" in table, "quat_wxyz" in table
    if has_rpy == has_quat:
        raise ConfigError(
            f"{where}: give exactly one of rpy (3 radians) or quat_wxyz (4 numbers), "
            f"got {'both' if has_rpy else 'neither'}"
        )
    rpy = None
    if has_rpy:
        rpy = tuple(float(v) for v in _vector(table["rpy"], 3, f"{where}.rpy"))
        rot = rpy_to_matrix(np.array(rpy))
    else:
        quat = _vector(table["quat_wxyz"], 4, f"{where}.quat_wxyz")
        try:
            rot = quat_wxyz_to_matrix(quat)
        except ConfigError as err:
            raise ConfigError(f"{where}.quat_wxyz: {err}") from None
    width = _positive_int(table["width"], f"{where}.width")
    height = _positive_int(table["height"], f"{where}.height")
    has_fovy, has_k = "fovy_deg" in table, "intrinsics" in table
    if has_fovy == has_k:
        raise ConfigError(
            f"{where}: give exactly one of fovy_deg or an [cameras.{name}.intrinsics] table "
            f"(fx, fy, cx, cy), got {'both' if has_fovy else 'neither'}"
        )
    try:
        if has_fovy:
            intrinsics = Intrinsics.from_fovy(
                _number(table["fovy_deg"], f"{where}.fovy_deg"), width, height
            )
        else:
            k = table["intrinsics"]
            if not isinstance(k, dict):
                raise ConfigError(f"{where}.intrinsics: expected a table of fx, fy, cx, cy")
            check_keys(k, _INTRINSICS_KEYS, f"{where}.intrinsics")
            missing = [key for key in _INTRINSICS_KEYS if key not in k]
            if missing:
                raise ConfigError(
                    f"{where}.intrinsics: missing {', '.join(missing)} (required: fx, fy, cx, cy)"
                )
            vals = {key: _number(k[key], f"{where}.intrinsics.{key}") for key in _INTRINSICS_KEYS}
            intrinsics = Intrinsics(**vals, width=width, height=height)
    except ConfigError as err:
        msg = str(err)
        raise ConfigError(msg if msg.startswith(src) else f"{where}: {msg}") from None
    depth_min = _number(table.get("depth_min", DEFAULT_DEPTH_MIN), f"{where}.depth_min")
    depth_max = _number(table.get("depth_max", DEFAULT_DEPTH_MAX), f"{where}.depth_max")
    if not 0.0 < depth_min < depth_max:
        raise ConfigError(
            f"{where}.depth_min/depth_max: need 0 < depth_min < depth_max (metres), "
            f"got {depth_min}, {depth_max}"
        )
    serial = table.get("serial")
    if serial is not None and (not isinstance(serial, str) or not serial.strip()):
        raise ConfigError(
            f"{where}.serial: expected the device's serial as a string, got {serial!r}"
        )
    return CameraMount(
        name=name,
        parent=parent,
        parent_T_camlink=make_transform(rot, xyz),
        intrinsics=intrinsics,
        depth_min=depth_min,
        depth_max=depth_max,
        source=src,
        serial=serial,
        rpy=rpy,
    )


def parse_mounts(
    data: Mapping[str, Any], *, source: str = "<mounts>", bodies: Iterable[str] | None = None
) -> dict[str, CameraMount]:
    """Mounts from an already-parsed TOML document (see :func:`load_mounts`)."""
    check_keys(data, _TOP_KEYS, source)
    cameras = data.get("cameras")
    if not isinstance(cameras, dict) or not cameras:
        raise ConfigError(f"{source}: needs at least one [cameras.<name>] table")
    body_tuple = tuple(bodies) if bodies is not None else None
    return {name: _parse_camera(name, table, source, body_tuple) for name, table in cameras.items()}


def load_mounts(
    path: str | Path = DEFAULT_MOUNTS_PATH, *, bodies: Iterable[str] | None = None
) -> dict[str, CameraMount]:
    """Read camera mounts from a TOML file: ``{camera name: CameraMount}`` in file order.

    ``bodies``: if given, the body names of the robot; a mount whose parent is not among them is
    rejected (the error lists them). :func:`traj_vln_mj.robot.robot_spec` checks parents anyway.
    Raises :class:`ConfigError` naming the file and the field for anything invalid.
    """
    path = Path(path)
    data = read_toml(path, what="camera mounts file")
    return parse_mounts(data, source=str(path), bodies=bodies)


# --- believed mounts -------------------------------------------------------------------------


def believed_intrinsics(
    mounts: Mapping[str, CameraMount] | None, camera: str, frame_intrinsics: Intrinsics
) -> Intrinsics:
    """The pinhole model (pixels) the ROBOT deprojects ``camera``'s frames with.

    ``mounts``: the believed mounts (None: the robot knows the true camera, ``frame_intrinsics``,
    the K of the rendered or recorded frame). The believed K must describe an image of the frame's
    size; otherwise :class:`ConfigError` naming the file and both sizes.
    """
    if mounts is None:
        return frame_intrinsics
    mount = mounts.get(camera)
    if mount is None:
        raise ConfigError(
            f"the believed mounts have no camera {camera!r}; cameras: {', '.join(mounts) or '-'}"
        )
    k = mount.intrinsics
    if (k.width, k.height) != (frame_intrinsics.width, frame_intrinsics.height):
        raise ConfigError(
            f"{mount.source or '<mount>'}: cameras.{camera}: the believed image is "
            f"{k.width}x{k.height} px but the camera's frames are "
            f"{frame_intrinsics.width}x{frame_intrinsics.height} px (set width, height to the "
            "frame's and scale fx, fy, cx, cy with them)"
        )
    return k
