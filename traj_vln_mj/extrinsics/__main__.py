"""``python -m traj_vln_mj.extrinsics check|fit|sensitivity|target|capture|calibrate``.

- ``check``: does a mount config put the calibration markers where they are? (exit 0 pass, 1 fail)
- ``fit``: estimate the camera's mount from RGB-D frames; writes an updated mounts TOML + report.
- ``sensitivity``: waypoint error and teacher-episode effect of each parameter's error.
- ``target``: write the printable calibration mat (PNG) for the real robot.
- ``capture``: grab a frame folder from a RealSense camera (needs pyrealsense2).
- ``calibrate``: the guided multi-pose procedure (waist poses, coverage, joint fit, report).

Frames come from ``--frames FOLDER`` (recorded: color.png, depth.png in mm, intrinsics.json) or,
by default, from a render of the calibration scene with the TRUE mounts ``--render-with``
(default assets/g1/mounts.toml). Errors exit 2 with a message and write nothing.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.sdk_base import SdkBase, SdkBaseConfig
from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.extrinsics.calibrate import (
    GuidedRobot,
    PosedRobot,
    SimulatedRobot,
    check_poses,
    record_poses,
)
from traj_vln_mj.extrinsics.calibration_scene import build_rig
from traj_vln_mj.extrinsics.check import check_markdown
from traj_vln_mj.extrinsics.commands import (
    Inputs,
    default_mounts_path,
    fit_markdown,
    gather,
    run_check,
    run_fit,
)
from traj_vln_mj.extrinsics.frames_io import capture_realsense
from traj_vln_mj.extrinsics.joint_fit import JointFitConfig, Placement
from traj_vln_mj.extrinsics.multi_pose import gather_poses
from traj_vln_mj.extrinsics.outputs import atomic_write_bytes, encode_png, jsonable, write_all
from traj_vln_mj.extrinsics.pdf import mat_pdf, png_with_dpi, tiling
from traj_vln_mj.extrinsics.report import Tolerance, report_markdown, run_joint_fit
from traj_vln_mj.extrinsics.sensitivity import (
    DEFAULT_AMOUNTS,
    episode_effects,
    markdown_tables,
    plot_png,
    read_doc_with_markers,
    sensitivity_table,
    splice_markdown,
    waypoint_csv,
)
from traj_vln_mj.extrinsics.target import CalibrationTarget, load_target, named_target, target_toml
from traj_vln_mj.extrinsics.views import WAIST_POSES_29DOF, WAIST_POSES_YAW_ONLY
from traj_vln_mj.geometry import invert_transform, make_transform, rpy_to_matrix
from traj_vln_mj.realsense import RealsenseFrames
from traj_vln_mj.recording import check_recording_target
from traj_vln_mj.robot import PinocchioCameras, load_mounts

#: The plants the extrinsics tools render with (``--plant``).
ExtrinsicsPlant = Literal[PlantKind.KINEMATIC, PlantKind.PHYSICS]


@dataclass(kw_only=True)
class _Common:
    mounts: Path | None = None
    """Mount config to check / start from (the robot's believed mounts; default the shipped)."""
    camera: str = "head"
    """Camera name in the mounts."""
    frames: Path | None = None
    """Recorded frame folder (color.png, depth.png, intrinsics.json[, joints.json]) or a
    recording (deploy --record: RealSense .db3 + state.jsonl; its joint states are used)."""
    recording_frame: int = -1
    """With --frames RECORDING: which frame of the camera (0 first, -1 the last)."""
    render_with: Path | None = None
    """Without --frames: render the calibration scene with these TRUE mounts (default shipped)."""
    target: Path | None = None
    """Calibration mat layout TOML (default: the built-in layout, see `target`)."""
    robot_xml: Path | None = None
    """Another G1 MJCF with the official body names."""
    depth_noise: bool = False
    """Rendered frames: add D435-like stereo depth noise."""
    seed: int = 0
    plant: Annotated[ExtrinsicsPlant, tyro.conf.EnumChoicesFromValues] = PlantKind.KINEMATIC
    """Rendered frames: the robot posed in the stand pose, or standing on its locomotion policy
    (pelvis lower and tilted; base_T_cam then uses the body state it was rendered in)."""


@dataclass(kw_only=True)
class Check(_Common):
    """Detect the mat's markers, deproject them with the configured K and base_T_cam, report."""

    out: Path | None = None
    """Folder for check.json, check.md, check_overlay.png (optional)."""
    tolerance_mm: float = 20.0
    """Largest acceptable marker 3D error."""
    min_markers: int = 4
    expected_fov_deg: tuple[float, float] | None = None
    """Expected (horizontal, vertical) field of view, e.g. from the datasheet."""


@dataclass(kw_only=True)
class Fit(_Common):
    """Fit height, roll, pitch from the floor plane (and x, y, yaw from the mat) and write a new
    mounts TOML with a before/after report."""

    out: Path = Path("calibration")
    """Output folder: mounts.toml, report.json, report.md, overlay_before/after.png."""
    mode: Literal["auto", "plane", "6dof"] = "auto"
    """plane: height/roll/pitch only; 6dof: needs the mat; auto: 6dof when the mat is seen."""
    min_points: int = 12
    """Fewest detected target points (4 per marker + board corners) for a 6-DoF fit."""
    save_frames: bool = False
    """Also write the frame used (rendered frames: to re-run on them with --frames)."""
    poses: list[Path] = field(default_factory=list)
    """Joint fit: recordings (recording capture, extrinsics calibrate) and / or frame folders
    from several waist poses; estimates the mount and the mat's placement together."""
    joint: bool = False
    """Joint fit on renders of the calibration scene in the default waist poses (simulation)."""
    stride: int = 1
    """--poses RECORDING: use every stride-th frame."""
    placement: Literal["floor", "free"] = "floor"
    """The mat lies on the floor (x, y, yaw estimated) or anywhere (6 DoF, e.g. a wall)."""
    prior_sigma_mm: float | None = None
    """Hand-measured placement (the layout's) as a prior with this std in x, y (with
    --prior-sigma-deg); needed for a yaw-only pose set (23-DoF G1)."""
    prior_sigma_deg: float | None = None
    depth_scale: bool = False
    """Also estimate the depth scale (measured / true depth) from the depth at the markers."""
    serial: str | None = None
    """The camera's serial for the report and the fitted mounts (default: what the recording
    names; the project's recorder stores the camera name there)."""
    tolerance_mm: float = 5.0
    """Verdict: largest acceptable 95 % interval / change of x, y, z."""
    tolerance_deg: float = 0.2
    """Verdict: largest acceptable 95 % interval / change of roll, pitch, yaw."""
    mat_offset: tuple[float, float, float] | None = None
    """Rendered frames only: lay the mat off its layout by (x m, y m, yaw deg)."""
    image_noise: float = 0.0
    """Rendered frames only: Gaussian noise (grey levels) on the colour images."""


@dataclass(kw_only=True)
class Calibrate:
    """Guided calibration: take the waist poses one by one (simulation: the robot is driven;
    --robot: a person sets them), record frame + joint states + IMU of each, show the coverage,
    then fit the mount and the mat's placement jointly (OUT/recording, OUT/fit/report.md)."""

    out: Path = Path("calibration")
    """Output folder: recording/ (the frames and states) and fit/ (mounts.toml, report)."""
    mounts: Path | None = None
    """The robot's believed mounts (default the shipped)."""
    camera: str = "head"
    target: Path | None = None
    """The mat's layout TOML (written by `target`; default the built-in layout)."""
    variant: Literal["29dof", "23dof"] = "29dof"
    """29dof: waist yaw and pitch poses; 23dof: waist roll / pitch locked, yaw only (then give
    the measured placement as a prior)."""
    robot: bool = False
    """The real robot: prompt for each pose; frames from --realsense, states from --iface."""
    realsense: tuple[str, ...] = ()
    """--robot: CAMERA=SERIAL of the camera (e.g. head=123456789012)."""
    iface: str | None = None
    """--robot: record the joint states and IMU from DDS on this interface (listen only)."""
    domain: int = 0
    stop_when_enough: bool = False
    """Stop taking poses once the coverage says enough."""
    render_with: Path | None = None
    """Simulation: the TRUE mounts the scene renders (default shipped)."""
    mat_offset: tuple[float, float, float] | None = None
    """Simulation: lay the mat off its layout by (x m, y m, yaw deg)."""
    depth_noise: bool = False
    image_noise: float = 0.0
    seed: int = 0
    placement: Literal["floor", "free"] = "floor"
    prior_sigma_mm: float | None = None
    prior_sigma_deg: float | None = None
    depth_scale: bool = False
    """Also estimate the depth scale (measured / true depth) from the depth at the markers."""
    tolerance_mm: float = 5.0
    tolerance_deg: float = 0.2


@dataclass(kw_only=True)
class Sensitivity:
    """Perturb each parameter, report waypoint error at given ranges and teacher episodes."""

    out: Path = Path("sensitivity")
    """Output folder: sensitivity.md, sensitivity.csv, sensitivity.png, sensitivity.json."""
    mounts: Path | None = None
    """The TRUE mounts (default shipped)."""
    camera: str = "head"
    amounts: list[str] = field(default_factory=list)
    """NAME=VALUE overrides (m, deg, px), e.g. pitch=2 z=0.05; default x,y,z 0.02 m, angles 1
    deg, fx,fy,cx,cy 10 px. Give only some names with --only."""
    only: list[str] = field(default_factory=list)
    """Restrict to these parameters."""
    ranges: list[float] = field(default_factory=lambda: [1.0, 2.0, 3.0])
    """Floor ranges ahead of the robot (m)."""
    scene: list[str] = field(default_factory=lambda: ["plain_room", "apartment_1"])
    """Scenes whose teacher episodes are run (names or paths)."""
    episodes: int | None = None
    """Teacher episodes per scene and perturbation (default: all of each scene; 0 = skip)."""
    episode_scale: float = 3.0
    """Episodes use the amounts times this (small errors rarely change an episode)."""
    max_calls: int = 40
    plant: Annotated[ExtrinsicsPlant, tyro.conf.EnumChoicesFromValues] = PlantKind.KINEMATIC
    """What realises the teacher episodes' twists: kinematic (exact) or physics (the G1 on its
    locomotion policy: sway and tracking error on top of the mount error)."""
    update_doc: Path | None = None
    """Also write the tables into this Markdown file, between its
    <!-- sensitivity:begin --> and <!-- sensitivity:end --> lines (docs/extrinsics.md)."""


@dataclass(kw_only=True)
class Target:
    """Write the print-ready calibration mat: mat.pdf (exact size, tiled over sheets, crop
    marks, marker ids, robot side), layout.toml (what fit / check / calibrate read with
    --target) and mat.png (its physical resolution in the PNG's pHYs metadata)."""

    out: Path = Path("calibration_target")
    layout: Literal["default", "compact"] = "default"
    """Built-in layout: default (2.8 x 2.3 m) or compact (1.2 x 0.9 m, 25 A4 sheets)."""
    target: Path | None = None
    """A layout TOML instead of a built-in layout."""
    paper: Literal["A4", "Letter", "A3"] = "A4"
    """Sheet size the PDF is tiled over (portrait or landscape, whichever needs fewer)."""
    margin_mm: float = 12.0
    """Unprinted margin on every side of a sheet (printers cannot print to the edge)."""


@dataclass(kw_only=True)
class Capture:
    """Grab color.png + depth.png + intrinsics.json from a RealSense (needs pyrealsense2)."""

    out: Path = Path("frames")
    width: int = 640
    height: int = 480


Command = (
    Annotated[Check, tyro.conf.subcommand("check")]
    | Annotated[Fit, tyro.conf.subcommand("fit")]
    | Annotated[Sensitivity, tyro.conf.subcommand("sensitivity")]
    | Annotated[Target, tyro.conf.subcommand("target")]
    | Annotated[Capture, tyro.conf.subcommand("capture")]
    | Annotated[Calibrate, tyro.conf.subcommand("calibrate")]
)


def _target(path: Path | None) -> CalibrationTarget:
    return load_target(path) if path else CalibrationTarget()


def _inputs(args: _Common, target: CalibrationTarget) -> Inputs:
    return gather(
        args.camera,
        args.mounts or default_mounts_path(),
        frames=args.frames,
        render_with=args.render_with,
        target=target,
        robot_xml=args.robot_xml,
        depth_noise=args.depth_noise,
        seed=args.seed,
        plant=args.plant,
        recording_frame=args.recording_frame,
    )


def _check(args: Check) -> int:
    target = _target(args.target)
    res = run_check(
        _inputs(args, target),
        target,
        out=args.out,
        tolerance_m=args.tolerance_mm / 1000,
        min_markers=args.min_markers,
        expected_fov_deg=args.expected_fov_deg,
        robot_xml=args.robot_xml,
    )
    print(check_markdown(res))
    return 0 if res.ok else 1


def _fit(args: Fit) -> int:
    if args.poses or args.joint:
        return _joint_fit(args)
    target = _target(args.target)
    rep = run_fit(
        _inputs(args, target),
        target,
        args.out,
        mode=args.mode,
        min_points=args.min_points,
        save_frames=args.save_frames,
    )
    print(fit_markdown(rep))
    print(args.out)
    return 0


def _joint_cfg(args: Fit | Calibrate, target: CalibrationTarget) -> JointFitConfig:
    if (args.prior_sigma_mm is None) != (args.prior_sigma_deg is None):
        raise ConfigError("give both --prior-sigma-mm and --prior-sigma-deg, or neither")
    mm, deg = args.prior_sigma_mm, args.prior_sigma_deg  # both given or neither (above)
    if mm is not None and deg is not None and not (mm > 0 and deg > 0):
        raise ConfigError("--prior-sigma-mm and --prior-sigma-deg must be > 0")
    return JointFitConfig(
        placement=Placement(args.placement),
        prior_sigma_m=args.prior_sigma_mm / 1000 if args.prior_sigma_mm is not None else None,
        prior_sigma_deg=args.prior_sigma_deg,
        depth_scale=args.depth_scale,
        groups=target.group_names,
    )


def _mat_offset(offset: tuple[float, float, float] | None) -> np.ndarray | None:
    import math

    if offset is None:
        return None
    x, y, yaw = offset
    return make_transform(rpy_to_matrix((0.0, 0.0, math.radians(yaw))), (x, y, 0.0))


def _joint_fit(args: Fit) -> int:
    if args.frames is not None:
        raise ConfigError("--frames is one folder (single-pose fit); give --poses for a joint fit")
    if args.stride < 1:
        raise ConfigError(f"--stride must be >= 1, got {args.stride}")
    if args.poses and (args.mat_offset is not None or args.image_noise):
        raise ConfigError("--mat-offset and --image-noise apply to rendered frames only")
    target = _target(args.target)
    cfg = _joint_cfg(args, target)
    ps = gather_poses(
        args.camera,
        args.mounts or default_mounts_path(),
        target,
        inputs=args.poses,
        stride=args.stride,
        render_with=args.render_with,
        poses=WAIST_POSES_29DOF,
        base_T_layout=_mat_offset(args.mat_offset),
        depth_noise=args.depth_noise,
        image_noise=args.image_noise,
        seed=args.seed,
    )
    if args.serial:
        ps.serial = args.serial
    tol = Tolerance(mm=args.tolerance_mm, deg=args.tolerance_deg)
    rep = run_joint_fit(ps, args.out, cfg, tol)
    print(report_markdown(rep))
    print(args.out)
    return 0 if rep["good"] else 1


def _calibrate(args: Calibrate) -> int:
    target = _target(args.target)
    cfg = _joint_cfg(args, target)
    poses = WAIST_POSES_29DOF if args.variant == "29dof" else WAIST_POSES_YAW_ONLY
    check_poses(poses, args.variant)
    if args.variant == "23dof" and not cfg.has_prior:
        raise ConfigError(
            "a 23-DoF G1 (waist yaw only) cannot separate the mount's yaw from the mat's: give "
            "the measured placement as a prior (--prior-sigma-mm 20 --prior-sigma-deg 2)"
        )
    if args.robot and (args.mat_offset is not None or args.image_noise or args.render_with):
        raise ConfigError("--mat-offset, --image-noise and --render-with are for simulation")
    mounts_path = args.mounts or default_mounts_path()
    mounts = load_mounts(mounts_path)
    if args.camera not in mounts:
        raise UnknownNameError("camera", args.camera, mounts)
    recording = args.out / "recording"
    check_recording_target(recording)
    offset = _mat_offset(args.mat_offset)
    if args.robot:
        plant = None
        if args.iface is not None:
            plant = SdkBase(SdkBaseConfig(interface=args.iface, domain=args.domain, dry_run=True))
            plant.wait_odometry(2.0)
        frames = RealsenseFrames.from_serials(args.realsense, (args.camera,))
        robot: PosedRobot = GuidedRobot(frames=frames, plant=plant, camera=args.camera)
    else:
        true_mounts = load_mounts(args.render_with) if args.render_with else load_mounts()
        rig = build_rig(
            true_mounts, target, depth_noise=args.depth_noise, seed=args.seed, base_T_layout=offset
        )
        robot = SimulatedRobot(
            rig=rig, camera=args.camera, image_noise=args.image_noise, seed=args.seed
        )
    try:
        record_poses(
            robot,
            poses,
            recording,
            target,
            mounts_path,
            cfg,
            tolerance_mm=args.tolerance_mm,
            tolerance_deg=args.tolerance_deg,
            stop_when_enough=args.stop_when_enough,
        )
    finally:
        robot.close()
    ps = gather_poses(args.camera, mounts_path, target, inputs=[recording])
    serials = dict(w.partition("=")[::2] for w in args.realsense)
    if args.robot and serials.get(args.camera):
        ps.serial = serials[args.camera]  # the recorder stores the camera's name as its serial
    if not args.robot:
        import numpy as np

        ps.true_parent_T_camlink = true_mounts[args.camera].parent_T_camlink
        ps.true_base_T_layout = offset if offset is not None else np.eye(4)
    tol = Tolerance(mm=args.tolerance_mm, deg=args.tolerance_deg)
    rep = run_joint_fit(ps, args.out / "fit", cfg, tol)
    print(report_markdown(rep))
    print(args.out / "fit")
    return 0 if rep["good"] else 1


def parse_amounts(items: list[str], only: list[str]) -> dict[str, float]:
    """NAME=VALUE strings over the defaults, restricted to ``only`` if given."""

    amounts = dict(DEFAULT_AMOUNTS)
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in DEFAULT_AMOUNTS:
            raise ConfigError(
                f"--amounts {item!r}: expected NAME=VALUE with NAME one of "
                f"{', '.join(DEFAULT_AMOUNTS)}"
            )
        try:
            amounts[name] = float(value)
        except ValueError:
            raise ConfigError(f"--amounts {item!r}: {value!r} is not a number") from None
    if only:
        bad = sorted(set(only) - set(DEFAULT_AMOUNTS))
        if bad:
            raise ConfigError(f"--only {bad}: valid names {', '.join(DEFAULT_AMOUNTS)}")
        amounts = {k: v for k, v in amounts.items() if k in only}
    return amounts


def _sensitivity(args: Sensitivity) -> int:
    amounts = parse_amounts(args.amounts, args.only)
    mounts = load_mounts(args.mounts or default_mounts_path())
    if args.camera not in mounts:
        raise UnknownNameError("camera", args.camera, mounts)
    base_T_cam = PinocchioCameras(mounts=mounts).base_T_cam(args.camera)
    base_T_parent = base_T_cam @ invert_transform(mounts[args.camera].parent_T_cam)
    rows = sensitivity_table(mounts[args.camera], base_T_parent, amounts, args.ranges)
    eps = None
    if args.episodes is not None and args.episodes < 0:
        raise ConfigError(f"--episodes must be >= 0, got {args.episodes}")
    doc = None
    if args.update_doc is not None:  # checked before the episodes run
        doc = read_doc_with_markers(args.update_doc)
    if args.episodes != 0:
        scaled = {k: v * args.episode_scale for k, v in amounts.items()}
        eps = episode_effects(
            args.scene,
            args.camera,
            mounts,
            scaled,
            episodes=args.episodes,
            max_calls=args.max_calls,
            plant=args.plant,
        )
    tables = markdown_tables(rows, eps, " + ".join(args.scene))
    md = "# Extrinsics sensitivity: camera `" + args.camera + "`\n\n" + tables
    import json
    from dataclasses import asdict

    files = {
        "sensitivity.md": md.encode(),
        "sensitivity.csv": waypoint_csv(rows).encode(),
        "sensitivity.png": encode_png(plot_png(rows)),
        "sensitivity.json": (
            json.dumps(
                jsonable(
                    {
                        "waypoints": [asdict(r) for r in rows],
                        "episodes": [asdict(e) for e in eps] if eps else None,
                    }
                ),
                indent=2,
            )
            + "\n"
        ).encode(),
    }
    for name, data in files.items():
        atomic_write_bytes(args.out / name, data)
    if doc is not None and args.update_doc is not None:  # doc is read from --update-doc
        command = " ".join(["python -m traj_vln_mj.extrinsics sensitivity", *argv_of(args)])
        atomic_write_bytes(args.update_doc, splice_markdown(doc, tables, command).encode())
    print(md)
    print(args.out)
    return 0


def argv_of(args: Sensitivity) -> list[str]:
    """The options of ``args`` that differ from the defaults, as command-line words."""
    from dataclasses import fields

    default = Sensitivity()
    words: list[str] = []
    for f in fields(Sensitivity):
        value = getattr(args, f.name)
        if f.name in ("out", "update_doc") or value == getattr(default, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, list):
            words += [flag, *map(str, value)]
        else:
            words += [flag, str(value)]
    return words


def _target_cmd(args: Target) -> int:
    if not 0 <= args.margin_mm < 50:
        raise ConfigError(f"--margin-mm must be in [0, 50), got {args.margin_mm}")
    t = _target(args.target) if args.target else named_target(args.layout)
    w, h = t.mat_size_px
    tiles = tiling(t, args.paper, args.margin_mm)
    header = (
        f"Calibration mat layout written by `python -m traj_vln_mj.extrinsics target` "
        f"({args.target or args.layout}).\nLayout frame = the robot's base frame when the mat "
        f"lies as laid out: near edge {t.near_x} m ahead of the point under the pelvis, centred."
        "\nGive it to fit / check / calibrate with --target."
    )
    files = {
        args.out / "mat.pdf": mat_pdf(t, args.paper, args.margin_mm),
        args.out / "layout.toml": target_toml(t, header).encode(),
        args.out / "mat.png": png_with_dpi(t.mat_image(), t.res),
    }
    write_all(files)
    print(
        f"{args.out / 'mat.pdf'}: {w * t.res:.2f} x {h * t.res:.2f} m on {tiles.n_pages} "
        f"{args.paper} sheets ({tiles.cols} x {tiles.rows}"
        f"{', landscape' if tiles.landscape else ''}); print at 100 %, check each sheet's "
        "100 mm bar, trim at the crop marks and butt the "
        f"sheets edge to edge; lay the mat flat, its ROBOT SIDE edge toward the robot, about "
        f"{t.near_x} m in front of the point under the pelvis, centred (the joint fit estimates "
        f"the exact placement). {args.out / 'layout.toml'}: the layout for --target; "
        f"{args.out / 'mat.png'}: {w}x{h} px at {1000 * t.res:g} mm per pixel"
    )
    return 0


def _capture(args: Capture) -> int:
    capture_realsense(args.out, width=args.width, height=args.height)
    print(args.out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; exit code 0 ok, 1 check failed, 2 bad input."""
    return cli.run(
        Command,  # type: ignore[arg-type]
        _dispatch,
        argv,
        prog="python -m traj_vln_mj.extrinsics",
        signals=cli.Signals.RAISE,
    )


def _dispatch(args: Check | Fit | Sensitivity | Target | Capture | Calibrate) -> int:
    """Run the subcommand ``args`` is."""
    if isinstance(args, Check):
        return _check(args)
    if isinstance(args, Fit):
        return _fit(args)
    if isinstance(args, Sensitivity):
        return _sensitivity(args)
    if isinstance(args, Target):
        return _target_cmd(args)
    if isinstance(args, Calibrate):
        return _calibrate(args)
    return _capture(args)


if __name__ == "__main__":
    sys.exit(main())
