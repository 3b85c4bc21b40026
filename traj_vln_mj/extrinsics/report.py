"""The joint fit's calibration report: ``report.md`` / ``report.json``, overlays, fitted mounts.

- Parameters of the mount (x, y, z mm; roll, pitch, yaw deg) before and after, the change, the
  1-sigma uncertainty and the 95 % interval (1.96 sigma), and the mat's estimated placement.
- Per-frame reprojection residuals (pixels) before (believed mount, the layout's placement) and
  after the fit, with each frame's waist pose.
- The device's intrinsics against the mounts file's (which differ, by how much); the fitted
  mounts file takes the device's values, and records the serial, the date and the residuals.
- A verdict against a tolerance (default 5 mm / 0.2 deg): the calibration is GOOD when every
  parameter is determined, its 95 % interval lies within the tolerance and the reprojection RMS is
  under ``max_rms_px``; the current mount then NEEDS UPDATING when the change exceeds it.
- ``overlay_before.png`` / ``overlay_after.png``: every frame (a grid) with the detected target
  points (green) and the points predicted by the believed (red) or fitted (blue) mount.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import dataclasses
import datetime as dt
import math
from dataclasses import dataclass

import cv2
import numpy as np

from traj_vln_mj.extrinsics.joint_fit import (
    JointFit,
    JointFitConfig,
    View,
    fit_joint,
    group_layouts,
    initial_params,
    layout_params,
    layout_points_in_base,
    mount_from_params,
    mount_params,
)
from traj_vln_mj.extrinsics.mount_edit import mount_table, mounts_toml
from traj_vln_mj.extrinsics.multi_pose import PoseSet, intrinsics_differences
from traj_vln_mj.extrinsics.outputs import encode_png, jsonable, write_all
from traj_vln_mj.geometry import (
    CAMLINK_T_CAM,
    Intrinsics,
    invert_transform,
    project_points,
    transform_points,
)
from traj_vln_mj.robot import CameraMount

_SCALE = {"x": 1000, "y": 1000, "z": 1000, "layout_x": 1000, "layout_y": 1000, "layout_z": 1000}
_UNIT = {n: "mm" for n in _SCALE}


def _display(name: str, v: float) -> float:
    """A parameter in report units: mm for lengths, degrees for angles, a ratio as is."""
    if name == "depth_scale":
        return float(v)
    return v * _SCALE[name] if name in _SCALE else math.degrees(v)


def _unit(name: str) -> str:
    return "ratio" if name == "depth_scale" else _UNIT.get(name, "deg")


#: Systematic floor added to every 95 % interval (mm for lengths, deg for angles): the bias of
#: sub-pixel corner detection on rendered frames that the residuals cannot show, measured by the
#: coverage study (tests/test_extrinsics_coverage_study.py: height about +0.5 mm); the depth
#: scale's 0.3 % covers the +0.2 % its depth samples at the marker centres show in simulation.
BIAS_FLOOR = {"mm": 0.5, "deg": 0.02, "ratio": 0.003}


def ci95(name: str, sigma: float) -> float:
    """95 % half-interval in report units: 1.96 sigma plus :data:`BIAS_FLOOR`."""
    return 1.96 * _display(name, sigma) + BIAS_FLOOR[_unit(name)]


@dataclass(frozen=True, kw_only=True)
class Tolerance:
    """Verdict tolerance: lengths (mm), angles (deg), reprojection RMS (px)."""

    mm: float = 5.0
    deg: float = 0.2
    max_rms_px: float = 1.0

    def of(self, name: str) -> float:
        """The tolerance of a parameter in report units (a depth scale: 1 %)."""
        return {"mm": self.mm, "deg": self.deg}.get(_unit(name), 0.01)


def predicted(view: View, parent_T_camlink: np.ndarray, layouts: list[np.ndarray]) -> np.ndarray:
    """(N, 2) pixels where ``view``'s target points land with this mount and the groups'
    placements ``layouts`` (4x4 ``base_T_layout`` each)."""
    cam_T_base = invert_transform(view.base_T_parent @ parent_T_camlink @ CAMLINK_T_CAM)
    pts = layout_points_in_base(view.layout_pts, view.groups, layouts)
    uv, _ = project_points(transform_points(cam_T_base, pts), view.intrinsics)
    return uv


def _rms(view: View, M, L) -> float:
    e = predicted(view, M, L) - view.uv
    return float(np.sqrt(np.nanmean(np.sum(e**2, axis=1))))


def fitted_mount(
    old: CameraMount, fit: JointFit, device: Intrinsics | None, serial: str | None = None
) -> CameraMount:
    """The mount with the fitted pose, the device's intrinsics (when known) and its serial (the
    mounts' ``serial`` field, which ``deploy`` checks against the camera it streams from)."""
    return dataclasses.replace(
        old,
        parent_T_camlink=fit.parent_T_camlink,
        intrinsics=device if device is not None else old.intrinsics,
        serial=serial or old.serial,
    )


def build_report(
    ps: PoseSet, fit: JointFit, cfg: JointFitConfig, tol: Tolerance, new_mount: CameraMount
) -> dict:
    """JSON-ready report (see the module docstring)."""
    old = ps.mounts[ps.camera]
    before = initial_params(old.parent_T_camlink, cfg)
    params = []
    for i, name in enumerate(fit.names):
        b, a, s = before[i], fit.params[i], fit.std[i]
        row = {
            "name": name,
            "unit": _unit(name),
            "before": _display(name, b),
            "after": _display(name, a),
            "change": _display(name, a - b),
            "sigma": _display(name, s),
            "ci95": ci95(name, s),
            "tolerance": tol.of(name),
        }
        if ps.true_parent_T_camlink is not None:
            truth = np.concatenate(
                [
                    mount_params(ps.true_parent_T_camlink),
                    np.tile(layout_params(ps.true_base_T_layout, cfg.placement), len(cfg.groups)),
                    [1.0] if cfg.depth_scale else [],
                ]
            )
            row["truth"] = _display(name, truth[i])
            row["error"] = _display(name, a - truth[i])
        params.append(row)
    M0, L0 = old.parent_T_camlink, [np.eye(4)] * len(cfg.groups)
    frames = []
    for v, e in zip(ps.views, fit.view_residuals, strict=False):
        frames.append(
            {
                "source": v.source,
                "waist_deg": [math.degrees(a) for a in v.waist],
                "points": v.n_points,
                "rms_before_px": _rms(v, M0, L0),
                "rms_after_px": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
                "max_after_px": float(np.max(np.linalg.norm(e, axis=1))),
            }
        )
    mount_rows = params[:6]
    determined = fit.observability.ok
    within = all(r["ci95"] <= r["tolerance"] for r in mount_rows)
    good = determined and within and fit.rms_px <= tol.max_rms_px
    change_big = any(abs(r["change"]) > r["tolerance"] for r in mount_rows)
    if not good:
        why = []
        if not determined:
            why.append(f"undetermined: {', '.join(fit.observability.undetermined)}")
        if not within:
            bad = [r["name"] for r in mount_rows if r["ci95"] > r["tolerance"]]
            why.append(f"95 % interval wider than the tolerance for {', '.join(bad)}")
        if fit.rms_px > tol.max_rms_px:
            why.append(f"reprojection RMS {fit.rms_px:.2f} px > {tol.max_rms_px} px")
        verdict = "POOR CALIBRATION: " + "; ".join(why) + " (record more poses; check K)"
    elif change_big:
        verdict = "GOOD CALIBRATION; the current mount is OFF by more than the tolerance: UPDATE it"
    else:
        verdict = "GOOD CALIBRATION; the current mount is within the tolerance"
    device = ps.device_intrinsics
    rep = {
        "camera": ps.camera,
        "sources": ps.sources,
        "serial": ps.serial,
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "placement_model": cfg.placement.value,
        "prior": (
            {"sigma_mm": 1000 * cfg.prior_sigma_m, "sigma_deg": cfg.prior_sigma_deg}
            if cfg.has_prior
            else None
        ),
        "verdict": verdict,
        "good": good,
        "update_needed": bool(good and change_big),
        "tolerance": dataclasses.asdict(tol),
        "parameters": params,
        "rms_px": fit.rms_px,
        "sigma_px": fit.sigma_px,
        "points": fit.n_points,
        "outliers": fit.n_outliers,
        "poses": fit.n_poses,
        "frames": frames,
        "skipped": ps.skipped,
        "observability": {
            "rank": fit.observability.rank,
            "condition": fit.observability.condition,
            "singular_values": list(fit.observability.singular_values),
            "undetermined": list(fit.observability.undetermined),
        },
        "intrinsics": (
            intrinsics_differences(old.intrinsics, device) if device is not None else None
        ),
        "mount_before": mount_table(old),
        "mount_after": mount_table(new_mount),
    }
    return rep


def report_markdown(rep: dict) -> str:
    """Human-readable report."""
    lines = [
        f"# Head-camera calibration: camera `{rep['camera']}`",
        "",
        f"**Verdict: {rep['verdict']}** (tolerance {rep['tolerance']['mm']} mm / "
        f"{rep['tolerance']['deg']} deg on the 95 % interval, reprojection RMS <= "
        f"{rep['tolerance']['max_rms_px']} px).",
        "",
        f"Sources: {', '.join(rep['sources'])}; serial {rep['serial']}; {rep['date']}. "
        f"{len(rep['frames'])} frames from {rep['poses']} waist poses, {rep['points']} target "
        f"points ({rep['outliers']} outliers dropped), reprojection RMS {rep['rms_px']:.3f} px. "
        f"Mat placement: {rep['placement_model']}"
        + (
            f", measured placement as a prior ({rep['prior']['sigma_mm']:g} mm, "
            f"{rep['prior']['sigma_deg']:g} deg)"
            if rep["prior"]
            else ", estimated (no prior)"
        )
        + ".",
        "",
        "## Parameters",
        "",
        "Mount `parent_T_camlink` (x, y, z, roll, pitch, yaw as in mounts.toml) and the mat's "
        "placement relative to its layout (layout_*). 95 %: 1.96 sigma from the Jacobian, scaled "
        f"by the residual variance, plus a bias floor of {BIAS_FLOOR['mm']} mm / "
        f"{BIAS_FLOOR['deg']} deg (sub-pixel detection bias measured on rendered frames; a "
        "printed mat adds its own print-scale and flatness errors).",
        "",
    ]
    has_truth = "truth" in rep["parameters"][0]
    head = "| parameter | unit | before | after | change | sigma | 95 % | tolerance |"
    sep = "|---|---|---:|---:|---:|---:|---:|---:|"
    if has_truth:
        head += " truth | error |"
        sep += "---:|---:|"
    lines += [head, sep]
    for r in rep["parameters"]:
        row = (
            f"| {r['name']} | {r['unit']} | {r['before']:.3f} | {r['after']:.3f} | "
            f"{r['change']:+.3f} | {r['sigma']:.3f} | +-{r['ci95']:.3f} | {r['tolerance']:g} |"
        )
        if has_truth:
            row += f" {r['truth']:.3f} | {r['error']:+.3f} |"
        lines.append(row)
    obs = rep["observability"]
    lines += [
        "",
        f"Observability: Jacobian rank {obs['rank']} of {len(obs['singular_values'])}, "
        f"condition {obs['condition']:.3g}"
        + (f"; UNDETERMINED: {', '.join(obs['undetermined'])}" if obs["undetermined"] else "")
        + ".",
        "",
        "## Per-frame residuals",
        "",
        "| frame | waist yaw / roll / pitch (deg) | points | RMS before (px) | RMS after (px) | "
        "max after (px) |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for f in rep["frames"]:
        w = " / ".join(f"{a:+.1f}" for a in f["waist_deg"])
        lines.append(
            f"| {f['source']} | {w} | {f['points']} | {f['rms_before_px']:.2f} | "
            f"{f['rms_after_px']:.3f} | {f['max_after_px']:.3f} |"
        )
    if rep["skipped"]:
        lines += ["", "Frames left out: " + "; ".join(rep["skipped"]) + "."]
    k = rep["intrinsics"]
    if k is not None:
        lines += [
            "",
            "## Intrinsics: mounts file vs the device",
            "",
            "| | mounts file | device | difference |",
            "|---|---:|---:|---:|",
        ]
        for name in ("fx", "fy", "cx", "cy"):
            d = k[name]
            flag = " **differs**" if d["differs"] else ""
            lines.append(
                f"| {name} (px) | {d['configured']:.2f} | {d['device']:.2f} | "
                f"{d['difference']:+.2f}{flag} |"
            )
        s = k["size"]
        lines.append(
            f"| size | {s['configured'][0]}x{s['configured'][1]} | "
            f"{s['device'][0]}x{s['device'][1]} | {'**differs**' if s['differs'] else 'same'} |"
        )
        lines += ["", "The fitted mounts file takes the device's intrinsics."]
    mb, ma = rep["mount_before"], rep["mount_after"]
    lines += [
        "",
        "## Mount",
        "",
        f"`{rep['camera']}` on `{ma['parent']}`: xyz {mb['xyz']} -> {ma['xyz']} m, rpy "
        f"{mb['rpy']} -> {ma['rpy']} rad. Written to `mounts.toml` (all cameras, same schema).",
        "",
        "Overlays: `overlay_before.png` (believed mount, the layout's placement: red) and "
        "`overlay_after.png` (fitted: blue), green dots the detected points, one tile per frame.",
        "",
    ]
    return "\n".join(lines)


def mounts_file(ps: PoseSet, new_mount: CameraMount, rep: dict) -> str:
    """The fitted mounts TOML, its header recording the serial, the date and the residuals."""
    mounts = dict(ps.mounts)
    mounts[ps.camera] = new_mount
    std = {r["name"]: r["sigma"] for r in rep["parameters"][:6]}
    header = "\n".join(
        [
            "Camera mounts written by `python -m traj_vln_mj.extrinsics fit` (joint fit).",
            f"calibration.{ps.camera}.serial = {rep['serial']!r}",
            f"calibration.{ps.camera}.date = {rep['date']!r}",
            f"calibration.{ps.camera}.frames = {len(rep['frames'])} ({rep['poses']} waist poses)",
            f"calibration.{ps.camera}.rms_px = {rep['rms_px']:.4f}",
            f"calibration.{ps.camera}.frame_rms_px = "
            + str([round(f["rms_after_px"], 4) for f in rep["frames"]]),
            f"calibration.{ps.camera}.sigma = "
            + ", ".join(f"{k} {v:.3f} {_unit(k)}" for k, v in std.items()),
            f"calibration.{ps.camera}.verdict = {rep['verdict']!r}",
            f"Camera {ps.camera!r}: pose fitted, intrinsics from the device; schema as "
            "assets/g1/mounts.toml.",
        ]
    )
    return mounts_toml(mounts, header)


def overlay_grid(ps: PoseSet, M: np.ndarray, L: list, color, label: str) -> np.ndarray:
    """Every frame at half size in a grid: detected points (green) and predicted (``color``)."""
    tiles = []
    for f, v in zip(ps.frames, ps.views, strict=True):
        img = np.ascontiguousarray(f.rgb.copy())
        for p in predicted(v, M, L):
            if np.all(np.isfinite(p)):
                cv2.drawMarker(
                    img, (int(round(p[0])), int(round(p[1]))), color, cv2.MARKER_CROSS, 9, 2
                )
        for p in v.uv:
            cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 3, (40, 220, 40), -1)
        cv2.putText(
            img, f"{label}: {v.source}"[:70], (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1
        )
        tiles.append(cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))
    cols = min(4, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    h, w = tiles[0].shape[:2]
    grid = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        th, tw = t.shape[:2]
        grid[r * h : r * h + th, c * w : c * w + tw] = t
    return grid


def overlays(ps: PoseSet, fit: JointFit, cfg: JointFitConfig) -> tuple[np.ndarray, np.ndarray]:
    """(before, after) overlay grids."""
    old = ps.mounts[ps.camera].parent_T_camlink
    before = overlay_grid(ps, old, [np.eye(4)] * len(cfg.groups), (255, 60, 60), "before")
    after = overlay_grid(
        ps,
        mount_from_params(fit.params[:6]),
        group_layouts(fit.params, cfg),
        (0, 120, 255),
        "after",
    )
    return before, after


def run_joint_fit(
    ps: PoseSet, out, cfg: JointFitConfig | None = None, tol: Tolerance | None = None
) -> dict:
    """Fit ``ps`` jointly and write ``mounts.toml``, ``report.md``, ``report.json`` and the
    overlays to ``out`` (everything computed first; nothing written on error)."""
    import json
    from pathlib import Path

    cfg = cfg or JointFitConfig()
    tol = tol or Tolerance()
    old = ps.mounts[ps.camera]
    fit = fit_joint(ps.views, old.parent_T_camlink, cfg)
    new_mount = fitted_mount(old, fit, ps.device_intrinsics, ps.serial)
    rep = build_report(ps, fit, cfg, tol, new_mount)
    before, after = overlays(ps, fit, cfg)
    out = Path(out)
    write_all(
        {
            out / "mounts.toml": mounts_file(ps, new_mount, rep).encode(),
            out / "report.json": (json.dumps(jsonable(rep), indent=2) + "\n").encode(),
            out / "report.md": report_markdown(rep).encode(),
            out / "overlay_before.png": encode_png(before),
            out / "overlay_after.png": encode_png(after),
        }
    )
    return rep
