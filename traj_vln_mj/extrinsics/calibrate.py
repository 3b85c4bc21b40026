"""``extrinsics calibrate``: the guided procedure. Take the waist poses one by one, record a frame
and the body state in each (the project's recording format), say after each how well the views
so far determine the mount (coverage), then fit jointly and write the report.

- Simulation (default): the kinematic G1 in the calibration scene is driven through the poses
  (``--render-with`` the true mounts, ``--mat-offset`` the mat's true placement).
- Real robot (``--robot``): the person sets each pose by hand (damping mode) or teleoperation
  (the 29-DoF G1's waist through the arm SDK); the tool says which pose is next, waits for Enter,
  grabs a frame from the RealSense and the joint states / IMU from DDS (``--iface``; listen only,
  nothing is sent) and shows the live coverage. Untested without the hardware.

Coverage: the Jacobian of the views so far at the believed mount, with an assumed detection noise
``sigma_px``, predicts each mount parameter's 95 % interval; the set is ENOUGH when every
parameter is determined, every interval is within the tolerance and at least ``min_poses``
distinct poses were taken. A degenerate set (one pose, markers on a line, yaw only without a
prior) is named as such.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from traj_vln_mj.errors import CalibrationError
from traj_vln_mj.extrinsics.frames_io import RgbdFrame
from traj_vln_mj.extrinsics.joint_fit import (
    MOUNT_PARAMS,
    DegenerateViewsError,
    JointFitConfig,
    View,
    check_views,
    distinct_poses,
    predicted_uncertainty,
)
from traj_vln_mj.extrinsics.views import WaistPose, view_from_frame
from traj_vln_mj.recording import RecordingWriter, StateSample
from traj_vln_mj.robot import PinocchioCameras, load_mounts
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1
from traj_vln_mj.sensors import Frame

_MOUNT_UNITS = (1000.0, 1000.0, 1000.0, 180 / math.pi, 180 / math.pi, 180 / math.pi)


class Coverage(NamedTuple):
    """How well the views so far determine the mount: ``ci95`` per mount parameter (mm, deg;
    inf where undetermined), ``enough``, and ``reason`` (what is missing, or "enough")."""

    n_views: int
    n_poses: int
    ci95: tuple[float, ...]
    undetermined: tuple[str, ...]
    enough: bool
    reason: str

    def line(self) -> str:
        """One line for the live display."""
        ci = ", ".join(
            f"{n} +-{v:.2f}"
            for n, v in zip(("x", "y", "z", "roll", "pitch", "yaw"), self.ci95, strict=True)
        )
        return f"{self.n_views} views, {self.n_poses} poses; 95 %: {ci} (mm, deg); {self.reason}"


def coverage(
    views: Sequence[View],
    believed_parent_T_camlink: np.ndarray,
    cfg: JointFitConfig | None = None,
    *,
    tolerance_mm: float = 5.0,
    tolerance_deg: float = 0.2,
    sigma_px: float = 0.5,
) -> Coverage:
    """Coverage of ``views`` (see the module docstring)."""
    cfg = cfg or JointFitConfig()
    inf = (math.inf,) * 6
    views = [v for v in views if v.n_points >= cfg.min_points_per_view]
    try:
        n_poses = check_views(views, cfg)
    except DegenerateViewsError as err:
        n = len(views)
        poses = max(distinct_poses(views, cfg.same_pose_deg)) + 1 if views else 0
        return Coverage(n, poses, inf, (), False, f"not yet: {err}")
    obs, std = predicted_uncertainty(views, believed_parent_T_camlink, cfg, sigma_px)
    if not obs.ok:
        return Coverage(
            len(views),
            n_poses,
            inf,
            obs.undetermined,
            False,
            f"not yet: cannot determine {', '.join(obs.undetermined)} (add waist pitch poses, "
            "or a placement prior)",
        )
    ci = tuple(float(1.96 * s * u) for s, u in zip(std[:6], _MOUNT_UNITS, strict=True))
    tol = (tolerance_mm,) * 3 + (tolerance_deg,) * 3
    wide = [n for n, c, t in zip(MOUNT_PARAMS, ci, tol, strict=True) if c > t]
    if n_poses < cfg.min_poses:
        return Coverage(
            len(views), n_poses, ci, (), False, f"not yet: {cfg.min_poses} poses needed"
        )
    if wide:
        return Coverage(
            len(views), n_poses, ci, (), False, f"not yet: {', '.join(wide)} still too uncertain"
        )
    return Coverage(len(views), n_poses, ci, (), True, "enough")


# --- the procedure -------------------------------------------------------------------------------


class Shot(NamedTuple):
    """One pose's frame (a :class:`~traj_vln_mj.sensors.Frame`) and body state."""

    frame: object
    body: BodyState


@dataclass
class SimulatedRobot:
    """The kinematic G1 in the calibration scene, posed by its waist (see :func:`build_rig`)."""

    rig: object
    camera: str
    image_noise: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def take(self, pose: WaistPose) -> Shot:
        """Drive the waist to ``pose`` and take a frame."""

        self.rig.set_joints(pose.joints())
        f = self.rig.render(self.camera)
        rgb = f.rgb
        if self.image_noise > 0:
            noisy = rgb.astype(np.float32) + self._rng.normal(0.0, self.image_noise, rgb.shape)
            rgb = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        frame = Frame(camera=self.camera, rgb=rgb, depth=f.depth, intrinsics=f.intrinsics)
        return Shot(frame=frame, body=self.rig.body_state())

    def close(self) -> None:
        """Free the renderer."""
        self.rig.close()


@dataclass
class GuidedRobot:
    """The real robot: a person sets each pose; frames from a RealSense, states over DDS."""

    frames: object
    plant: object | None
    camera: str
    ask: Callable[[str], str] = input

    def take(self, pose: WaistPose) -> Shot:
        """Ask for ``pose``, wait for Enter, take a frame and the body state."""
        self.ask(
            f"set the waist to {pose.label()} (hands off the camera, feet where they are), then "
            "press Enter "
        )
        frame = self.frames.frame(self.camera, depth=True)
        body = self.plant.body_state() if self.plant is not None else BodyState()
        return Shot(frame=frame, body=body)

    def close(self) -> None:
        """Release the camera."""
        close = getattr(self.frames, "close", None)
        if callable(close):
            close()


def record_poses(
    robot,
    poses: Sequence[WaistPose],
    recording: Path,
    target,
    mounts_path: Path,
    cfg: JointFitConfig,
    *,
    tolerance_mm: float = 5.0,
    tolerance_deg: float = 0.2,
    stop_when_enough: bool = False,
    report: Callable[[str], None] = print,
) -> list[Coverage]:
    """Take every pose (until ENOUGH with ``stop_when_enough``), recording each frame and its
    body state into ``recording`` and reporting the coverage after each; returns the coverages.
    The recording is removed on error."""

    mounts = load_mounts(mounts_path)
    camera = robot.camera
    pin = PinocchioCameras(mounts=mounts)
    views: list[View] = []
    out: list[Coverage] = []
    with RecordingWriter(recording, source="extrinsics calibrate", mounts=mounts_path) as writer:
        for i, pose in enumerate(poses):
            shot = robot.take(pose)
            wall = time.time()
            writer.frame(shot.frame, wall=wall)
            writer.state(
                StateSample(
                    wall=wall,
                    time=float(i),
                    event="frame",
                    odometry=(0.0, 0.0, 0.0),
                    body=shot.body,
                    camera=camera,
                )
            )
            f = shot.frame
            body = shot.body
            rgbd = RgbdFrame(
                rgb=f.rgb,
                depth=f.depth,
                intrinsics=f.intrinsics,
                joints=dict(body.joint_positions),
                pelvis={
                    "roll": body.pelvis_roll,
                    "pitch": body.pelvis_pitch,
                    "height": body.pelvis_height,
                },
                source=f"pose {i + 1} ({pose.label()})",
            )
            views.append(view_from_frame(rgbd, target, pin, camera))
            cov = coverage(
                views,
                mounts[camera].parent_T_camlink,
                cfg,
                tolerance_mm=tolerance_mm,
                tolerance_deg=tolerance_deg,
            )
            out.append(cov)
            report(
                f"pose {i + 1}/{len(poses)} {pose.label()}: {views[-1].n_points} points; "
                f"{cov.line()}"
            )
            if stop_when_enough and cov.enough:
                break
    if not out[-1].enough:
        report(f"coverage NOT reached after {len(out)} poses: {out[-1].reason}")
    return out


def check_poses(poses: Sequence[WaistPose], variant: str) -> None:
    """Refuse waist poses the variant cannot take (23-DoF: waist roll / pitch locked)."""

    for p in poses:
        for name, v in p.joints().items():
            lo, hi = G1.JOINT_LIMITS[name]
            if not lo <= v <= hi:
                raise CalibrationError(
                    f"waist pose {p.label()}: {name} {math.degrees(v):.1f} deg is outside "
                    f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg"
                )
        if variant == "23dof" and (p.roll or p.pitch):
            raise CalibrationError(
                f"waist pose {p.label()}: a 23-DoF G1 has waist roll and pitch locked; use yaw only"
            )
