"""The ``check`` and ``fit`` commands: gather a frame (rendered or recorded), run, write outputs.

Inputs: the mount config to check / start from (the robot's BELIEVED mounts) and either
recorded frames (``frames``: a folder, see :mod:`frames_io`) or a render of the calibration scene
with the TRUE mounts (``render_with``; the simulated robot stands at the mat's origin). Every
output is computed before the first file is written, and each file is written atomically.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.check import (
    CheckResult,
    check_frame,
    check_markdown,
    marker_errors,
    mujoco_vs_pinocchio,
    pose_dict,
    pose_difference,
    rendered_intrinsics,
    reprojection_rms,
)
from traj_vln_mj.extrinsics.detect import Detections, detect_target
from traj_vln_mj.extrinsics.fit import FitResult, fit_frame, mount_from_base_T_cam
from traj_vln_mj.extrinsics.frames_io import (
    RgbdFrame,
    read_frame,
    read_recorded_frame,
    write_frame,
)
from traj_vln_mj.extrinsics.mount_edit import mount_table, mounts_toml
from traj_vln_mj.extrinsics.outputs import atomic_write_bytes, encode_png, jsonable
from traj_vln_mj.extrinsics.target import CalibrationTarget
from traj_vln_mj.geometry import Intrinsics, invert_transform, project_points, transform_points
from traj_vln_mj.recording import is_recording
from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH, CameraMount, PinocchioCameras, load_mounts
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1


@dataclass
class Inputs:
    """A frame plus everything the believed config says about the camera that took it."""

    camera: str
    frame: RgbdFrame
    mounts: dict[str, CameraMount]
    believed_base_T_cam: np.ndarray
    base_T_parent: np.ndarray
    true_base_T_cam: np.ndarray | None
    reference_intrinsics: Intrinsics
    reference_source: str
    joints: dict[str, float] | None


def gather(
    camera: str,
    mounts_path: str | Path,
    *,
    frames: str | Path | None = None,
    render_with: str | Path | None = None,
    target: CalibrationTarget | None = None,
    robot_xml: str | Path | None = None,
    depth_noise: bool = False,
    seed: int = 0,
    plant: PlantKind = PlantKind.KINEMATIC,
    recording_frame: int = -1,
) -> Inputs:
    """Load the believed mounts and one frame (recorded, or rendered with ``render_with``).

    ``plant="physics"``: the rendered robot stands on its locomotion policy; the believed
    ``base_T_cam`` then uses the body state it was rendered in (joints, pelvis roll / pitch and
    height), as the real robot does with its IMU."""
    target = target or CalibrationTarget()
    mounts = load_mounts(mounts_path)
    if camera not in mounts:
        raise CalibrationError(f"{mounts_path}: no camera {camera!r}; cameras: {', '.join(mounts)}")
    true_T = None
    body = None
    if frames is not None:
        recorded = is_recording(frames)  # a recording, or a frame folder
        if recorded:
            frame = read_recorded_frame(frames, camera, recording_frame)
        else:
            frame = read_frame(frames)
        joints = frame.joints
        if frame.pelvis is not None:
            body = BodyState(
                joint_positions=dict(joints or {}),
                pelvis_roll=frame.pelvis["roll"],
                pelvis_pitch=frame.pelvis["pitch"],
                pelvis_height=frame.pelvis["height"],
            )
        ref = frame.intrinsics
        ref_src = f"{frame.source}'s stream" if recorded else f"{frames}/intrinsics.json"
    else:
        true_mounts = load_mounts(render_with) if render_with else load_mounts()
        if camera not in true_mounts:
            raise CalibrationError(f"{render_with}: no camera {camera!r} to render")
        rig = build_rig(
            true_mounts,
            target,
            robot_xml=robot_xml,
            depth_noise=depth_noise,
            seed=seed,
            plant=plant,
        )
        try:
            f = rig.render(camera)
            true_T = rig.base_T_cam(camera)
            joints = rig.joint_positions()
            body = rig.body_state()
            ref = rendered_intrinsics(rig.model, rig.robot.camera_id(camera))
        finally:
            rig.close()
        frame = RgbdFrame(
            rgb=f.rgb,
            depth=f.depth,
            intrinsics=f.intrinsics,
            joints=joints,
            source=f"render of {render_with or 'the default mounts'} ({plant} plant)",
            pelvis={
                "roll": body.pelvis_roll,
                "pitch": body.pelvis_pitch,
                "height": body.pelvis_height,
            },
        )
        ref_src = "the rendered MuJoCo camera"
    # the robot's own forward kinematics (pinocchio), as on the real robot; checks the parent body
    pin = PinocchioCameras(robot_xml, mounts=mounts)
    believed = pin.base_T_cam(camera, body if body is not None else joints)
    base_T_parent = believed @ invert_transform(mounts[camera].parent_T_cam)
    return Inputs(
        camera=camera,
        frame=frame,
        mounts=mounts,
        believed_base_T_cam=believed,
        base_T_parent=base_T_parent,
        true_base_T_cam=true_T,
        reference_intrinsics=ref,
        reference_source=ref_src,
        joints=joints,
    )


# --- check ---------------------------------------------------------------------------------------


def run_check(
    inputs: Inputs,
    target: CalibrationTarget,
    *,
    out: str | Path | None = None,
    tolerance_m: float = 0.02,
    min_markers: int = 4,
    expected_fov_deg: tuple[float, float] | None = None,
    robot_xml: str | Path | None = None,
) -> CheckResult:
    """Check the believed mount against the frame; write ``check.json`` + ``check.md`` +
    ``check_overlay.png`` to ``out`` if given (nothing on error)."""
    agreement = mujoco_vs_pinocchio(
        inputs.mounts, inputs.camera, robot_xml=robot_xml, joints=inputs.joints
    )
    mount = inputs.mounts[inputs.camera]
    res = check_frame(
        inputs.frame,
        mount,
        inputs.believed_base_T_cam,
        target,
        reference_intrinsics=inputs.reference_intrinsics,
        reference_source=inputs.reference_source,
        expected_fov_deg=expected_fov_deg,
        tolerance_m=tolerance_m,
        min_markers=min_markers,
        agreement=agreement,
    )
    if out is not None:
        det = detect_target(inputs.frame, target)
        overlay = draw_overlay(
            inputs.frame.rgb,
            det,
            target,
            mount.intrinsics,
            inputs.believed_base_T_cam,
            (255, 60, 60),
            "configured",
        )
        data = {"check": res.to_json(), "source": inputs.frame.source}
        if inputs.true_base_T_cam is not None:
            data["true_pose"] = pose_dict(inputs.true_base_T_cam)
        files = {
            Path(out) / "check.json": (json.dumps(jsonable(data), indent=2) + "\n").encode(),
            Path(out) / "check.md": check_markdown(res).encode(),
            Path(out) / "check_overlay.png": encode_png(overlay),
        }
        for p, b in files.items():
            atomic_write_bytes(p, b)
    return res


# --- overlays ------------------------------------------------------------------------------------


def draw_overlay(
    rgb: np.ndarray,
    det: Detections,
    target: CalibrationTarget,
    intrinsics: Intrinsics,
    base_T_cam: np.ndarray,
    color: tuple[int, int, int],
    label: str,
) -> np.ndarray:
    """RGB image: detected marker corners (green dots) and the known marker outlines projected
    with ``intrinsics`` + ``base_T_cam`` (``color``), so the misfit is visible."""
    img = np.ascontiguousarray(rgb.copy())
    cam_T_base = invert_transform(base_T_cam)
    for mid, corners in target.marker_corners_base().items():
        uv, z = project_points(transform_points(cam_T_base, corners), intrinsics)
        if np.all(np.isfinite(uv)) and np.all(z > 0):
            pts = np.rint(uv).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], True, color, 2, cv2.LINE_AA)
            c = uv.mean(axis=0)
            cv2.putText(
                img,
                str(mid),
                (int(c[0]) - 8, int(c[1]) + 5),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                color,
                1,
                cv2.LINE_AA,
            )
    board = target.board_corners_base()
    if len(board):
        uv, z = project_points(transform_points(cam_T_base, board), intrinsics)
        for p in uv[np.all(np.isfinite(uv), axis=1) & (z > 0)]:
            cv2.drawMarker(img, (int(round(p[0])), int(round(p[1]))), color, cv2.MARKER_CROSS, 8, 1)
    for corners in det.markers.values():
        for p in corners:
            cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 3, (40, 220, 40), -1)
    for p in det.board_corners:
        cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 2, (40, 220, 40), -1)
    cv2.rectangle(img, (0, 0), (img.shape[1], 22), (255, 255, 255), -1)
    cv2.putText(
        img,
        f"{label}: outlines = known markers projected; dots = detected",
        (6, 16),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        color,
        1,
        cv2.LINE_AA,
    )
    return img


# --- fit -----------------------------------------------------------------------------------------


def _errors_summary(
    frame: RgbdFrame,
    det: Detections,
    target: CalibrationTarget,
    k: Intrinsics,
    T: np.ndarray,  # noqa: N803 - base_T_cam
) -> dict:
    errs = marker_errors(frame, det, target, k, T)
    norms = [e.error_norm for e in errs]
    return {
        "n_markers": len(errs),
        "mean_marker_error_mm": 1000 * float(np.mean(norms)) if norms else None,
        "max_marker_error_mm": 1000 * float(np.max(norms)) if norms else None,
        "reprojection_rms_px": reprojection_rms(det, target, k, T),
        "markers": {e.id: [1000 * v for v in e.error] for e in errs},
    }


def fit_report(
    inputs: Inputs, res: FitResult, target: CalibrationTarget, new_mount: CameraMount
) -> dict:
    """Before/after report (JSON-ready): poses, marker errors, evidence, truth if known."""
    k = inputs.frame.intrinsics
    before, after = inputs.believed_base_T_cam, res.fitted_base_T_cam
    old = inputs.mounts[inputs.camera]
    rep: dict[str, Any] = {
        "camera": inputs.camera,
        "source": inputs.frame.source,
        "mode": res.mode,
        "before": {
            "pose": pose_dict(before),
            **_errors_summary(inputs.frame, res.detections, target, k, before),
        },
        "after": {
            "pose": pose_dict(after),
            **_errors_summary(inputs.frame, res.detections, target, k, after),
        },
        "change": pose_difference(before, after),
        "mount_before": mount_table(old),
        "mount_after": mount_table(new_mount),
        "floor": {
            "height_m": res.floor.height_m,
            "roll_deg": math.degrees(res.floor.roll_rad),
            "pitch_deg": math.degrees(res.floor.pitch_rad),
            "inliers": res.floor.n_inliers,
            "points": res.floor.n_points,
            "rms_mm": 1000 * res.floor.rms_m,
        },
    }
    if res.target is not None:
        rep["pnp"] = {
            "pose": pose_dict(res.target.pnp_base_T_cam),
            "points": res.target.n_points,
            "rms_px": res.target.pnp_rms_px,
            "fused_rms_px": res.target.fused_rms_px,
            "pnp_vs_fitted": pose_difference(res.target.pnp_base_T_cam, after),
        }
    if inputs.true_base_T_cam is not None:
        truth = pose_dict(inputs.true_base_T_cam)
        rep["true_pose"] = truth
        for key, T in (("before", before), ("after", after)):
            p = pose_dict(T)
            rep[key]["error_vs_truth"] = {
                "x_mm": 1000 * (p["x"] - truth["x"]),
                "y_mm": 1000 * (p["y"] - truth["y"]),
                "height_mm": 1000 * (p["z"] - truth["z"]),
                "roll_deg": p["roll_deg"] - truth["roll_deg"],
                "pitch_deg": p["pitch_deg"] - truth["pitch_deg"],
                "yaw_deg": p["yaw_deg"] - truth["yaw_deg"],
            }
    return rep


def fit_markdown(rep: dict) -> str:
    """Human-readable before/after report."""
    b, a = rep["before"], rep["after"]
    lines = [
        f"# Extrinsics fit: camera `{rep['camera']}` ({rep['mode']})",
        "",
        f"Source: {rep['source']}. Floor plane: {rep['floor']['inliers']} of "
        f"{rep['floor']['points']} depth samples, RMS {rep['floor']['rms_mm']:.2f} mm.",
        "",
        "| | x (m) | y (m) | height (m) | roll (deg) | pitch (deg) | yaw (deg) | mean / max "
        "marker error (mm) | reprojection RMS (px) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def row(name: str, d: dict, errs: dict | None = None) -> str:
        p = d.get("pose", d)
        e = (
            f"{errs['mean_marker_error_mm']:.1f} / {errs['max_marker_error_mm']:.1f}"
            if errs and errs.get("mean_marker_error_mm") is not None
            else ""
        )
        rms = f"{errs['reprojection_rms_px']:.2f}" if errs else ""
        return (
            f"| {name} | {p['x']:.4f} | {p['y']:.4f} | {p['z']:.4f} | {p['roll_deg']:.3f} | "
            f"{p['pitch_deg']:.3f} | {p['yaw_deg']:.3f} | {e} | {rms} |"
        )

    lines.append(row("before (believed)", b, b))
    lines.append(row("after (fitted)", a, a))
    if "pnp" in rep:
        lines.append(row("PnP only", rep["pnp"]["pose"]))
    if "true_pose" in rep:
        lines.append(row("truth (render)", rep["true_pose"]))
        lines += [
            "",
            "| error vs truth | x (mm) | y (mm) | height (mm) | roll (deg) | "
            "pitch (deg) | yaw (deg) |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for key in ("before", "after"):
            e = rep[key]["error_vs_truth"]
            lines.append(
                f"| {key} | {e['x_mm']:+.2f} | {e['y_mm']:+.2f} | {e['height_mm']:+.2f} "
                f"| {e['roll_deg']:+.4f} | {e['pitch_deg']:+.4f} | {e['yaw_deg']:+.4f} |"
            )
    mb, ma = rep["mount_before"], rep["mount_after"]
    lines += [
        "",
        f"Mount `{rep['camera']}` on `{ma['parent']}`: xyz {mb['xyz']} -> {ma['xyz']} m, "
        f"rpy {mb['rpy']} -> {ma['rpy']} rad.",
        "",
        "Overlays: `overlay_before.png` (believed mount) and `overlay_after.png` (fitted): the "
        "outlines are the known markers projected with each pose; green dots are the detections.",
    ]
    if rep["mode"] == "plane":
        lines.append("Plane mode: x, y and yaw are not observable from the floor and were kept.")
    return "\n".join(lines) + "\n"


def run_fit(
    inputs: Inputs,
    target: CalibrationTarget,
    out: str | Path,
    *,
    mode: str = "auto",
    min_points: int = 12,
    save_frames: bool = False,
) -> dict:
    """Fit, then write ``mounts.toml`` (all cameras, this one updated), ``report.json``,
    ``report.md``, ``overlay_before.png`` and ``overlay_after.png`` into ``out``."""
    cam = inputs.camera
    mount = inputs.mounts[cam]
    res = fit_frame(
        inputs.frame,
        inputs.believed_base_T_cam,
        target,
        mode=mode,
        depth_range=(mount.depth_min, mount.depth_max),
        min_points=min_points,
    )
    new_T = mount_from_base_T_cam(inputs.base_T_parent, res.fitted_base_T_cam)
    new_mount = dataclasses.replace(mount, parent_T_camlink=new_T)
    new_mounts = dict(inputs.mounts)
    new_mounts[cam] = new_mount
    rep = fit_report(inputs, res, target, new_mount)
    header = (
        f"Camera mounts written by `python -m traj_vln_mj.extrinsics fit` ({res.mode}) "
        f"from {inputs.frame.source}.\nCamera {cam!r} refitted; schema as "
        "assets/g1/mounts.toml."
    )
    k = inputs.frame.intrinsics
    files = {
        "mounts.toml": mounts_toml(new_mounts, header).encode(),
        "report.json": (json.dumps(jsonable(rep), indent=2) + "\n").encode(),
        "report.md": fit_markdown(rep).encode(),
        "overlay_before.png": encode_png(
            draw_overlay(
                inputs.frame.rgb,
                res.detections,
                target,
                k,
                inputs.believed_base_T_cam,
                (255, 60, 60),
                "before",
            )
        ),
        "overlay_after.png": encode_png(
            draw_overlay(
                inputs.frame.rgb,
                res.detections,
                target,
                k,
                res.fitted_base_T_cam,
                (0, 170, 255),
                "after",
            )
        ),
    }
    out = Path(out)
    for name, data in files.items():
        atomic_write_bytes(out / name, data)
    if save_frames:
        write_frame(out / "frame", inputs.frame)
    return rep


def default_mounts_path() -> Path:
    """The shipped mounts file."""

    return Path(DEFAULT_MOUNTS_PATH)


def default_camera() -> str:
    """The down-looking camera."""
    return G1.HEAD_CAMERA
