"""Views for the joint fit: waist poses, frames taken in them, and the evidence each one gives.

A view is one RGB-D frame with the body state it was taken in (joint positions, pelvis roll /
pitch from the IMU, pelvis height). Its detected target points and the parent body's pose from
the robot's own forward kinematics (:meth:`PinocchioCameras.base_T_cam`, the one ``base_T_cam``)
make a :class:`~traj_vln_mj.extrinsics.joint_fit.View`.

Waist poses: the 29-DoF G1 has waist yaw, roll and pitch; 23-DoF units have only waist yaw (roll
and pitch locked), so a 23-DoF pose set is yaw-only and needs the measured placement as a prior
(see :mod:`joint_fit`). On the real 29-DoF robot the waist is commanded through the arm SDK
(``rt/arm_sdk``) or set by hand in damping mode; this module only says which poses to take.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.extrinsics.detect import correspondences, detect_target
from traj_vln_mj.extrinsics.fit import D435_DEPTH_F_PX
from traj_vln_mj.extrinsics.frames_io import RgbdFrame
from traj_vln_mj.extrinsics.joint_fit import View
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import invert_transform
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.sensors import DepthNoise

DEG = math.pi / 180


@dataclass(frozen=True, kw_only=True)
class WaistPose:
    """A torso pose by its waist joints (radians): yaw about the pelvis z, pitch, roll."""

    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0

    def joints(self) -> dict[str, float]:
        """The waist joint positions by official name."""
        return {
            "waist_yaw_joint": self.yaw,
            "waist_roll_joint": self.roll,
            "waist_pitch_joint": self.pitch,
        }

    def label(self) -> str:
        """e.g. ``yaw +20 pitch -8 deg``."""
        return (
            f"yaw {math.degrees(self.yaw):+.0f} pitch {math.degrees(self.pitch):+.0f} "
            f"roll {math.degrees(self.roll):+.0f} deg"
        )


#: The default pose set of a 29-DoF G1: centre, yaw left / right, pitch forward / back and two
#: diagonals (every pose keeps most of the default mat in the head camera's view).
WAIST_POSES_29DOF = (
    WaistPose(),
    WaistPose(yaw=18 * DEG),
    WaistPose(yaw=-18 * DEG),
    WaistPose(pitch=10 * DEG),
    WaistPose(pitch=-10 * DEG),
    WaistPose(yaw=12 * DEG, pitch=8 * DEG),
    WaistPose(yaw=-12 * DEG, pitch=-8 * DEG),
)
#: A 23-DoF G1 (waist roll and pitch locked): yaw only; needs the placement prior.
WAIST_POSES_YAW_ONLY = (
    WaistPose(),
    WaistPose(yaw=18 * DEG),
    WaistPose(yaw=-18 * DEG),
    WaistPose(yaw=9 * DEG),
    WaistPose(yaw=-9 * DEG),
)


def waist_of(joints: Mapping[str, float] | None) -> tuple[float, float, float]:
    """(yaw, roll, pitch) waist joint positions (rad) of a joint map (missing: 0)."""
    j = joints or {}
    return (
        float(j.get("waist_yaw_joint", 0.0)),
        float(j.get("waist_roll_joint", 0.0)),
        float(j.get("waist_pitch_joint", 0.0)),
    )


def body_of(frame: RgbdFrame) -> BodyState:
    """The body state a frame carries (joints, pelvis; defaults: the stand pose, upright)."""
    if frame.pelvis is None:
        return BodyState(joint_positions=dict(frame.joints or {}))
    return BodyState(
        joint_positions=dict(frame.joints or {}),
        pelvis_roll=frame.pelvis["roll"],
        pelvis_pitch=frame.pelvis["pitch"],
        pelvis_height=frame.pelvis["height"],
    )


def view_from_frame(
    frame: RgbdFrame,
    target: CalibrationTarget,
    pin,
    camera: str,
) -> View:
    """The joint fit's evidence from one frame: detected target points (layout frame) and the
    parent body's ``base_T_parent`` by the robot's kinematics of the frame's body state (``pin``:
    a :class:`PinocchioCameras` built with the believed mounts)."""
    det = detect_target(frame, target)
    uv, pts, labels = correspondences(det, target)
    base_T_cam = pin.base_T_cam(camera, body_of(frame))
    base_T_parent = base_T_cam @ invert_transform(pin.mounts[camera].parent_T_cam)
    depth_pts, depth_m, depth_std, depth_ids = marker_depths(frame, det, target)
    groups = np.array([target.group_of(lb) for lb in labels], dtype=int)
    depth_groups = np.array([target.group_of(f"marker{i}.c") for i in depth_ids], dtype=int)
    return View(
        source=frame.source,
        base_T_parent=base_T_parent,
        uv=uv,
        layout_pts=pts,
        labels=tuple(labels),
        intrinsics=frame.intrinsics,
        waist=waist_of(frame.joints),
        depth_pts=depth_pts,
        depth_m=depth_m,
        depth_std_m=depth_std,
        groups=groups if target.groups else None,
        depth_groups=depth_groups if target.groups else None,
    )


def _diagonal_crossing(c: np.ndarray) -> np.ndarray:
    """Pixel where a quadrilateral's diagonals cross: the image of the square's centre."""
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        return c.mean(axis=0)
    t = ((q - p)[0] * s[1] - (q - p)[1] * s[0]) / den
    return p + t * r


def marker_depths(frame: RgbdFrame, det, target: CalibrationTarget, window: int = 2):
    """Depth at each detected floor marker's centre: (M, 3) layout points, (M,) median depth of
    the valid pixels within ``window`` of the centre (metres), (M,) its noise std (the D435
    model plus 2 mm) and the (M,) marker ids."""

    centres = target.marker_centers_base()
    h, w = frame.depth.shape
    pts, depth, ids = [], [], []
    for mid, corners in det.markers.items():
        u, v = np.rint(_diagonal_crossing(corners)).astype(int)
        if not (window <= u < w - window and window <= v < h - window):
            continue
        patch = frame.depth[v - window : v + window + 1, u - window : u + window + 1]
        good = patch[np.isfinite(patch) & (patch > 0)]
        if len(good) >= 3:
            pts.append(centres[mid])
            depth.append(float(np.median(good)))
            ids.append(mid)
    if not pts:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0), []
    d = np.array(depth)
    std = DepthNoise().std(d, D435_DEPTH_F_PX) + 0.002
    return np.array(pts), d, std, ids


def render_pose_frames(
    rig, camera: str, poses, *, image_noise: float = 0.0, seed: int = 0
) -> list[RgbdFrame]:
    """Frames of ``camera`` with the simulated robot's waist in each of ``poses`` (the rig's
    kinematic G1; the feet and pelvis stay). ``image_noise``: std (grey levels) of Gaussian
    noise added to the colour image."""
    rng = np.random.default_rng(seed)
    frames = []
    for i, pose in enumerate(poses):
        rig.set_joints(pose.joints())
        f = rig.render(camera)
        rgb = f.rgb
        if image_noise > 0:
            noisy = rgb.astype(np.float32) + rng.normal(0.0, image_noise, rgb.shape)
            rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        frames.append(
            RgbdFrame(
                rgb=rgb,
                depth=f.depth,
                intrinsics=f.intrinsics,
                joints=rig.joint_positions(),
                source=f"render {i + 1} ({pose.label()})",
                pelvis={"roll": 0.0, "pitch": 0.0, "height": rig.body_state().pelvis_height},
            )
        )
    rig.set_joints(WaistPose().joints())
    return frames
