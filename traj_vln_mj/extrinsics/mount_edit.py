"""Edit camera mounts: perturb one (for sensitivity studies and tests), write a mounts TOML.

A perturbation changes the mount as a team would edit ``mounts.toml``: ``x, y, z`` (metres) add to
``xyz`` and ``roll, pitch, yaw`` (radians) to the URDF ``rpy`` of ``parent_T_camlink``; ``fx, fy,
cx, cy`` (pixels) to the intrinsics. The writer keeps the schema of ``assets/g1/mounts.toml``.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import tomli_w

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import Intrinsics, make_transform, matrix_to_rpy, rpy_to_matrix
from traj_vln_mj.robot import CameraMount

#: Parameters a perturbation may change, with their units.
PARAMETERS = {
    "x": "m",
    "y": "m",
    "z": "m",
    "roll": "rad",
    "pitch": "rad",
    "yaw": "rad",
    "fx": "px",
    "fy": "px",
    "cx": "px",
    "cy": "px",
}


def perturbed_mount(mount: CameraMount, **deltas: float) -> CameraMount:
    """A copy of ``mount`` with the given parameters changed (see the module docstring)."""
    unknown = sorted(set(deltas) - set(PARAMETERS))
    if unknown:
        raise ConfigError(
            f"unknown mount parameter(s) {', '.join(unknown)}; valid: {', '.join(PARAMETERS)}"
        )
    T = np.array(mount.parent_T_camlink)
    xyz = T[:3, 3] + np.array([deltas.get(k, 0.0) for k in ("x", "y", "z")])
    rpy = matrix_to_rpy(T[:3, :3]) + np.array(
        [deltas.get(k, 0.0) for k in ("roll", "pitch", "yaw")]
    )
    k = mount.intrinsics
    intr = Intrinsics(
        fx=k.fx + deltas.get("fx", 0.0),
        fy=k.fy + deltas.get("fy", 0.0),
        cx=k.cx + deltas.get("cx", 0.0),
        cy=k.cy + deltas.get("cy", 0.0),
        width=k.width,
        height=k.height,
    )
    return dataclasses.replace(
        mount, parent_T_camlink=make_transform(rpy_to_matrix(rpy), xyz), intrinsics=intr
    )


def perturbed_mounts(
    mounts: Mapping[str, CameraMount], camera: str, **deltas: float
) -> dict[str, CameraMount]:
    """All mounts, with ``camera`` perturbed."""
    if camera not in mounts:
        raise ConfigError(f"no camera {camera!r} in the mounts; cameras: {', '.join(mounts)}")
    out = dict(mounts)
    out[camera] = perturbed_mount(mounts[camera], **deltas)
    return out


def mount_table(mount: CameraMount) -> dict:
    """The ``[cameras.<name>]`` table of a mount (xyz + rpy, explicit intrinsics)."""
    T = mount.parent_T_camlink
    k = mount.intrinsics
    serial = {"serial": mount.serial} if mount.serial else {}
    return {
        **serial,
        "parent": mount.parent,
        "xyz": [round(float(v), 7) for v in T[:3, 3]],
        "rpy": [round(float(v), 9) for v in matrix_to_rpy(T[:3, :3])],
        "width": k.width,
        "height": k.height,
        "depth_min": float(mount.depth_min),
        "depth_max": float(mount.depth_max),
        "intrinsics": {"fx": float(k.fx), "fy": float(k.fy), "cx": float(k.cx), "cy": float(k.cy)},
    }


def mounts_toml(mounts: Mapping[str, CameraMount], header: str = "") -> str:
    """A mounts TOML (same schema as ``assets/g1/mounts.toml``) for all ``mounts``."""
    doc = {"cameras": {name: mount_table(m) for name, m in mounts.items()}}
    comment = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return comment + tomli_w.dumps(doc)


def degrees_to_radians(deltas: Mapping[str, float]) -> dict[str, float]:
    """Convert the angle entries (roll, pitch, yaw) of a delta dict from degrees to radians."""
    return {
        k: math.radians(v) if PARAMETERS.get(k) == "rad" else float(v) for k, v in deltas.items()
    }
