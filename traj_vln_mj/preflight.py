"""What deploy checks before the robot is commanded (pure; each a one-line error).

- :func:`check_watchdog_bounds`: the watchdog settings keep their guarantees (``command_duration``
  at most :data:`WATCHDOG_BOUNDS` 1 s, ``odom_timeout`` 2 s, ``planner_timeout`` 120 s).
- :func:`mount_problems`: the believed mounts are plausible for the device whose frames deploy
  uses: intrinsics within :data:`INTRINSICS_TOLERANCE` (5 %) of the device's own (same image
  size), the camera between :data:`CAMERA_HEIGHT_RANGE_M` (0.3-1.8 m) above the floor with the
  robot standing, no angle over pi (degrees written where radians go). :func:`check_mounts`
  raises on the first problem unless ``--accept-mounts``.
- :func:`check_serials`: each RealSense streams from the device its mount names (``serial``).
- :func:`check_one_robot`: exactly one DDS writer publishes odometry on the domain.
- :func:`check_frames_identity`: the twin serving the frames is the twin being commanded.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.robot.body_state import BodyState

#: Upper bounds of deploy's watchdog settings (seconds).
WATCHDOG_BOUNDS: dict[str, float] = {
    "command_duration": 1.0,
    "odom_timeout": 2.0,
    "planner_timeout": 120.0,
}
#: Believed intrinsics may differ from the device's by this fraction (fx, fy, cx, cy).
INTRINSICS_TOLERANCE = 0.05
#: Plausible camera heights above the floor with the robot standing (metres).
CAMERA_HEIGHT_RANGE_M = (0.3, 1.8)


class PreflightError(ConfigError):
    """A check before the robot is commanded failed (nothing was sent)."""


class ImplausibleMountError(PreflightError):
    """A believed mount is implausible for the device (override: ``--accept-mounts``)."""


def check_watchdog_bounds(**settings: float) -> None:
    """Each setting ``name=value`` must be in ``(0, WATCHDOG_BOUNDS[name]]``."""
    for name, value in settings.items():
        bound = WATCHDOG_BOUNDS[name]
        if not (math.isfinite(value) and 0 < value <= bound):
            flag = "--" + name.replace("_", "-")
            raise PreflightError(
                f"{flag} must be in (0, {bound:g}] s, got {value:g} (a longer one removes the "
                "guarantee that the robot stops in time)"
            )


def _relative(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-9)


def intrinsics_problem(believed: Intrinsics, device: Intrinsics, where: str) -> str | None:
    """Why ``believed`` does not describe the ``device``'s images, or None."""
    if (believed.width, believed.height) != (device.width, device.height):
        return (
            f"{where}: the mount's image is {believed.width}x{believed.height} px, the device's "
            f"{device.width}x{device.height} px"
        )
    for key in ("fx", "fy", "cx", "cy"):
        b, d = float(getattr(believed, key)), float(getattr(device, key))
        if _relative(b, d) > INTRINSICS_TOLERANCE:
            return (
                f"{where}.intrinsics.{key} = {b:g} is {100 * _relative(b, d):.0f} % off the "
                f"device's own {d:g} (tolerance {100 * INTRINSICS_TOLERANCE:.0f} %)"
            )
    return None


def mount_problems(
    mounts: Mapping[str, Any],
    device_intrinsics: Mapping[str, Intrinsics],
    camera_heights: Mapping[str, float],
) -> list[str]:
    """Every implausibility of the believed ``mounts`` (one line each, naming file and field):
    ``device_intrinsics`` are the frame source's own per camera, ``camera_heights`` each
    camera's height above the floor (m) with the robot standing."""
    problems: list[str] = []
    lo, hi = CAMERA_HEIGHT_RANGE_M
    for name, mount in mounts.items():
        where = f"{mount.source or '<mounts>'}: cameras.{name}"
        if mount.rpy is not None and any(abs(a) > math.pi for a in mount.rpy):
            problems.append(
                f"{where}.rpy = {list(mount.rpy)}: an angle over pi, degrees where radians go "
                f"(in radians: {[round(math.radians(a), 4) for a in mount.rpy]})"
            )
        if name in device_intrinsics:
            problem = intrinsics_problem(mount.intrinsics, device_intrinsics[name], where)
            if problem:
                problems.append(problem)
        height = camera_heights.get(name)
        if height is not None and not lo <= height <= hi:
            problems.append(
                f"{where}: the camera is {height:.2f} m above the floor with the robot standing "
                f"(plausible: {lo}-{hi} m)"
            )
    return problems


def check_mounts(problems: list[str], *, accept: bool) -> list[str]:
    """Raise on the first problem unless ``accept`` (then return them, to be reported)."""
    if problems and not accept:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise ImplausibleMountError(f"{problems[0]}{more}; fix the mounts or give --accept-mounts")
    return problems


def check_serials(mounts: Mapping[str, Any], serials: Mapping[str, str], source: str) -> None:
    """Each camera's device serial (``--realsense CAMERA=SERIAL``) must be the one its mount
    names (``serial`` in the mounts file, written by the extrinsics fit)."""
    for camera, serial in serials.items():
        mount = mounts.get(camera)
        if mount is None:
            raise PreflightError(
                f"--realsense names camera {camera!r}, which {source} has no mount for "
                f"(cameras: {', '.join(mounts)})"
            )
        if mount.serial is None:
            raise PreflightError(
                f'{source}: cameras.{camera} names no serial; add serial = "{serial}" if that '
                "device is the calibrated one (the extrinsics fit writes it)"
            )
        if str(mount.serial) != str(serial):
            raise PreflightError(
                f"the {camera} camera streams from device {serial} but {source} was calibrated "
                f"on device {mount.serial}: frames from another robot's camera?"
            )


def check_one_robot(writers: Iterable[Any], topic: str, domain: int) -> list[Any]:
    """Exactly one DDS writer of odometry on the domain (two robots on one domain both execute
    every command); returns the writers."""
    found = list(writers)
    if not found:
        raise PreflightError(f"no robot publishes {topic} on DDS domain {domain}")
    if len(found) > 1:
        raise PreflightError(
            f"{len(found)} writers publish {topic} on DDS domain {domain} (participants "
            f"{', '.join(sorted({w.participant for w in found}))}): more than one robot on the "
            "domain; give each robot its own domain"
        )
    return found


def check_frames_identity(identity: Mapping[str, Any], *, domain: int, writers: Iterable[Any]):
    """The twin serving the frames (its ``/identity``) must be the one publishing the odometry
    of the robot being commanded, on the same domain."""
    if int(identity.get("domain", -1)) != int(domain):
        raise PreflightError(
            f"the frames come from a twin on DDS domain {identity.get('domain')}, but deploy "
            f"commands domain {domain}: give the --frames-url of the twin on domain {domain}"
        )
    participants = {w.participant for w in writers}
    if identity.get("participant") not in participants:
        raise PreflightError(
            f"the frames come from twin {identity.get('instance')} (participant "
            f"{identity.get('participant')}), not from the robot deploy commands on domain "
            f"{domain} (participant {', '.join(sorted(participants))})"
        )


def camera_heights(cameras, names: Iterable[str]) -> dict[str, float]:
    """Each camera's optical centre height above the floor (m) with the robot standing (a
    :class:`~traj_vln_mj.robot.PinocchioCameras`)."""

    stand = BodyState()
    return {n: float(np.asarray(cameras.base_T_cam(n, stand))[2, 3]) for n in names}


__all__ = [
    "CAMERA_HEIGHT_RANGE_M",
    "INTRINSICS_TOLERANCE",
    "WATCHDOG_BOUNDS",
    "ImplausibleMountError",
    "PreflightError",
    "camera_heights",
    "check_frames_identity",
    "check_mounts",
    "check_one_robot",
    "check_serials",
    "check_watchdog_bounds",
    "intrinsics_problem",
    "mount_problems",
]
