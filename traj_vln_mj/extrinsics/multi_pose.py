"""Frames from several torso poses for the joint fit: recordings, frame folders or renders.

Inputs (any mix): a recording (:mod:`traj_vln_mj.recording`, e.g. ``recording capture`` or
``extrinsics calibrate``): every frame of the camera with the joint states and IMU of the state
nearest to it; a frame folder (:mod:`frames_io`, ``joints.json`` / ``pelvis.json`` beside it); or,
in simulation, renders of the calibration scene in a set of waist poses. Frames without enough
target points are left out (and listed); the device's intrinsics and serial come with them.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.frames_io import (
    RgbdFrame,
    open_recorded_camera,
    read_frame,
    recorded_rgbd_frame,
)
from traj_vln_mj.extrinsics.joint_fit import View
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.extrinsics.views import WaistPose, render_pose_frames, view_from_frame
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.realsense import RealsenseError
from traj_vln_mj.recording import RecordingError, is_recording
from traj_vln_mj.robot import CameraMount, PinocchioCameras, load_mounts


@dataclass
class PoseSet:
    """Frames of one camera from several poses, with what the believed config says.

    ``views[i]`` is the evidence of ``frames[i]``; ``skipped``: frames left out, with why.
    ``device_intrinsics`` / ``serial``: the camera's own (from the recording or frame folder).
    ``true_parent_T_camlink`` / ``true_base_T_layout``: the truth of a render (None otherwise).
    """

    camera: str
    mounts: dict[str, CameraMount]
    frames: list[RgbdFrame]
    views: list[View]
    skipped: list[str] = field(default_factory=list)
    device_intrinsics: Intrinsics | None = None
    serial: str | None = None
    sources: list[str] = field(default_factory=list)
    true_parent_T_camlink: np.ndarray | None = None
    true_base_T_layout: np.ndarray | None = None


def recorded_frames(folder: Path, camera: str, stride: int = 1) -> tuple[list[RgbdFrame], str]:
    """Every ``stride``-th frame of ``camera`` in a recording and the device serial it names."""

    try:
        rec, model, coeffs = open_recorded_camera(folder, camera)
        frames = [
            recorded_rgbd_frame(r, model, coeffs, f"{folder} {camera} frame {n + 1}")
            for n, r in enumerate(rec.frames((camera,)))
            if n % stride == 0
        ]
    except (RecordingError, RealsenseError) as err:
        raise CalibrationError(str(err)) from None
    return frames, recording_serial(folder, rec.manifest["cameras"][camera])


def recording_serial(folder: Path, name: str) -> str:
    """The serial number the RealSense recording file names ("unknown" if unreadable)."""
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]

        ctx = rs.context()
        dev = ctx.load_device(str(Path(folder) / name))
        try:
            return str(dev.get_info(rs.camera_info.serial_number))
        finally:
            dev.as_playback().pause()
    except Exception:  # no pyrealsense2, or a file it cannot open: the serial is unknown
        return "unknown"


def gather_poses(
    camera: str,
    mounts_path: str | Path,
    target: CalibrationTarget,
    *,
    inputs: Sequence[str | Path] = (),
    stride: int = 1,
    render_with: str | Path | None = None,
    poses: Sequence[WaistPose] = (),
    base_T_layout: np.ndarray | None = None,
    depth_noise: bool = False,
    image_noise: float = 0.0,
    seed: int = 0,
    min_points: int = 8,
) -> PoseSet:
    """Load the believed mounts and the frames of several poses (``inputs``: recordings or frame
    folders; without inputs: renders of ``render_with`` in ``poses``, the mat at
    ``base_T_layout``)."""

    mounts = load_mounts(mounts_path)
    if camera not in mounts:
        raise CalibrationError(f"{mounts_path}: no camera {camera!r}; cameras: {', '.join(mounts)}")
    frames: list[RgbdFrame] = []
    serials: list[str] = []
    true_mount = true_layout = None
    sources = []
    if inputs:
        for path in inputs:
            p = Path(path)
            if is_recording(p):
                got, serial = recorded_frames(p, camera, stride)
                frames += got
                serials.append(serial)
            elif p.is_dir():
                frames.append(read_frame(p))
            else:
                raise CalibrationError(
                    f"{p} is neither a recording (recording.json) nor a frame folder "
                    "(color.png, depth.png, intrinsics.json)"
                )
            sources.append(str(p))
    else:
        true_mounts = load_mounts(render_with) if render_with else load_mounts()
        if camera not in true_mounts:
            raise CalibrationError(f"{render_with}: no camera {camera!r} to render")
        rig = build_rig(
            true_mounts, target, depth_noise=depth_noise, seed=seed, base_T_layout=base_T_layout
        )
        try:
            frames = render_pose_frames(rig, camera, poses, image_noise=image_noise, seed=seed)
        finally:
            rig.close()
        true_mount = true_mounts[camera].parent_T_camlink
        true_layout = base_T_layout if base_T_layout is not None else np.eye(4)
        serials.append(f"{camera} (simulated)")
        sources.append(f"render of {render_with or 'the default mounts'} in {len(poses)} poses")
    if not frames:
        raise CalibrationError(f"no {camera} frames in {', '.join(map(str, inputs))}")
    pin = PinocchioCameras(mounts=mounts)
    views, kept, skipped = [], [], []
    for f in frames:
        v = view_from_frame(f, target, pin, camera)
        if v.n_points < min_points:
            skipped.append(f"{f.source}: {v.n_points} target points (need {min_points})")
            continue
        views.append(v)
        kept.append(f)
    return PoseSet(
        camera=camera,
        mounts=mounts,
        frames=kept,
        views=views,
        skipped=skipped,
        device_intrinsics=frames[0].intrinsics,
        serial=", ".join(sorted(set(serials))) if serials else "unknown",
        sources=sources,
        true_parent_T_camlink=true_mount,
        true_base_T_layout=true_layout,
    )


def intrinsics_differences(
    configured: Intrinsics, device: Intrinsics, tolerance_px: float = 0.5
) -> dict[str, dict[str, float]]:
    """fx, fy, cx, cy (pixels) of the mounts file against the device's: each with both values,
    the difference and whether it exceeds ``tolerance_px``; also the image size."""
    out = {}
    for name in ("fx", "fy", "cx", "cy"):
        a, b = float(getattr(configured, name)), float(getattr(device, name))
        out[name] = {
            "configured": a,
            "device": b,
            "difference": b - a,
            "differs": bool(abs(b - a) > tolerance_px),
        }
    same = (configured.width, configured.height) == (device.width, device.height)
    out["size"] = {
        "configured": [configured.width, configured.height],
        "device": [device.width, device.height],
        "differs": not same,
    }
    return out
