"""``sensitivity``: what a mount or intrinsics error costs, in waypoint metres and in episodes.

Waypoint error (numeric, through :func:`traj_vln_mj.geometry.deproject_pixels`): a floor point at
range ``r`` metres straight ahead of the base is projected with the TRUE camera (mount + K) to a
pixel and its true z-depth, then deprojected with the BELIEVED camera (one parameter perturbed);
the error is the distance between the believed and true points: horizontal (what the follower
walks to) and 3D. A point outside the true image is still computed (the ray geometry holds) and
flagged ``in_view = False``.

Episode effect: teacher episodes on shipped scenes with the sim rendering the true mounts and the
robot deprojecting with the believed ones, pose AND intrinsics (``run_episode(...,
believed_mounts=...)``): SR and NE per perturbation, and the PAIRED change of NE against the same
episodes unperturbed, with 95% bootstrap intervals (episodes are the resampled unit).
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from traj_vln_mj.config_tree import EpisodeBlock, EpisodeBlocks, episode_config
from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.episode import run_episode
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.summary import mean_interval
from traj_vln_mj.extrinsics.mount_edit import PARAMETERS, perturbed_mount
from traj_vln_mj.geometry import (
    deproject_pixels,
    in_image,
    invert_transform,
    project_points,
    transform_points,
)
from traj_vln_mj.planners import make_planner
from traj_vln_mj.robot import CameraMount
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world

#: Default perturbation per parameter: metres, DEGREES for angles, pixels.
DEFAULT_AMOUNTS = {
    "x": 0.02,
    "y": 0.02,
    "z": 0.02,
    "roll": 1.0,
    "pitch": 1.0,
    "yaw": 1.0,
    "fx": 10.0,
    "fy": 10.0,
    "cx": 10.0,
    "cy": 10.0,
}
DEFAULT_RANGES = (1.0, 2.0, 3.0)


def _unit(name: str) -> str:
    return "deg" if PARAMETERS[name] == "rad" else PARAMETERS[name]


@dataclass(frozen=True)
class WaypointRow:
    """Waypoint error for one perturbation at one range (metres)."""

    parameter: str
    amount: float
    unit: str
    range_m: float
    error_xy_m: float
    error_3d_m: float
    in_view: bool


def waypoint_errors(
    mount: CameraMount,
    base_T_parent: np.ndarray,
    parameter: str,
    amount: float,
    ranges: Sequence[float] = DEFAULT_RANGES,
    *,
    lateral: float = 0.0,
) -> list[WaypointRow]:
    """Waypoint errors at ``ranges`` (m ahead of the base, ``lateral`` m to the left) when
    ``parameter`` of ``mount`` is believed off by ``amount`` (metres, degrees or pixels)."""
    if parameter not in PARAMETERS:
        raise ConfigError(f"unknown parameter {parameter!r}; valid: {', '.join(PARAMETERS)}")
    delta = math.radians(amount) if PARAMETERS[parameter] == "rad" else float(amount)
    believed = perturbed_mount(mount, **{parameter: delta})
    true_T = base_T_parent @ mount.parent_T_cam
    bel_T = base_T_parent @ believed.parent_T_cam
    pts = np.array([[r, lateral, 0.0] for r in ranges])
    uv, z = project_points(transform_points(invert_transform(true_T), pts), mount.intrinsics)
    inside = in_image(uv, mount.intrinsics) & (z > 0)
    # the same pixel and true depth, deprojected with the believed K and base_T_cam
    est = deproject_pixels(uv, z, believed.intrinsics, bel_T)
    err = est - pts
    return [
        WaypointRow(
            parameter=parameter,
            amount=float(amount),
            unit=_unit(parameter),
            range_m=float(r),
            error_xy_m=float(np.linalg.norm(e[:2])),
            error_3d_m=float(np.linalg.norm(e)),
            in_view=bool(v),
        )
        for r, e, v in zip(ranges, err, inside, strict=True)
    ]


def sensitivity_table(
    mount: CameraMount,
    base_T_parent: np.ndarray,
    amounts: Mapping[str, float] | None = None,
    ranges: Sequence[float] = DEFAULT_RANGES,
) -> list[WaypointRow]:
    """:func:`waypoint_errors` for every parameter in ``amounts`` (default
    :data:`DEFAULT_AMOUNTS`)."""
    amounts = dict(DEFAULT_AMOUNTS if amounts is None else amounts)
    rows: list[WaypointRow] = []
    for name, amount in amounts.items():
        rows += waypoint_errors(mount, base_T_parent, name, amount, ranges)
    return rows


# --- episodes ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeRow:
    """Teacher episodes with one believed perturbation, against the same episodes unperturbed.

    ``sr`` / ``ne_m``: means over the episodes (SR a fraction, NE metres); ``ne_delta_m``: mean
    PAIRED change of NE (this row's NE minus the baseline's, episode by episode) with its 95%
    percentile-bootstrap interval ``[ne_delta_lo_m, ne_delta_hi_m]``; ``sr_lo`` / ``sr_hi``: the
    interval of SR. Intervals are None for fewer than 2 episodes (see
    :func:`traj_vln_mj.eval.summary.mean_interval`).
    """

    parameter: str
    amount: float
    unit: str
    episodes: int
    sr: float
    sr_lo: float | None
    sr_hi: float | None
    ne_m: float
    ne_delta_m: float
    ne_delta_lo_m: float | None
    ne_delta_hi_m: float | None


def episode_effects(
    scene_names: str | Sequence[str],
    camera: str,
    mounts: Mapping[str, CameraMount],
    amounts: Mapping[str, float],
    *,
    episodes: int | None = None,
    max_calls: int = 40,
    seed: int = 0,
    plant: PlantKind = PlantKind.KINEMATIC,
) -> list[EpisodeRow]:
    """Teacher episodes of ``scene_names`` (the first ``episodes`` of each; None: all) per
    perturbation and a baseline ``none`` row: the world renders ``mounts``; the robot deprojects
    with the perturbed ones (its ``base_T_cam`` and its intrinsics). ``plant``: what realises the
    twists (``kinematic`` or ``physics``, see ``build_world``)."""

    names = [scene_names] if isinstance(scene_names, str) else list(scene_names)
    cases = [("none", 0.0)] + list(amounts.items())
    cfg = episode_config(EpisodeBlocks(episode=EpisodeBlock(max_calls=max_calls)), seed=seed)
    srs: dict[str, list[float]] = {name: [] for name, _ in cases}
    nes: dict[str, list[float]] = {name: [] for name, _ in cases}
    for scene_name in names:
        scene = load_scene(scene_name)
        eps = list(scene.episodes)[:episodes]
        if not eps:
            raise ConfigError(f"scene {scene_name!r} has no episodes")
        world = build_world(scene, mounts=dict(mounts), seed=seed, plant=plant)
        try:
            for name, amount in cases:
                believed = None
                if name != "none":
                    delta = math.radians(amount) if PARAMETERS[name] == "rad" else float(amount)
                    believed = dict(mounts)
                    believed[camera] = perturbed_mount(mounts[camera], **{name: delta})
                for ep in eps:
                    planner = make_planner("teacher")
                    try:
                        res = run_episode(
                            world.episode_io(believed), planner, cfg, episode=ep, video=False
                        )
                    finally:
                        planner.close()
                    if res.metrics is None:  # only an episode without a goal has none
                        raise ConfigError(f"{scene_name} {ep.episode_id}: no metrics (no goal)")
                    srs[name].append(res.metrics.sr)
                    nes[name].append(res.metrics.ne)
        finally:
            world.close()
    base = np.asarray(nes["none"])
    rows: list[EpisodeRow] = []
    for name, amount in cases:
        sr = mean_interval(srs[name])
        ne_delta = mean_interval(list(np.asarray(nes[name]) - base))
        rows.append(
            EpisodeRow(
                parameter=name,
                amount=float(amount),
                unit=_unit(name) if name != "none" else "",
                episodes=len(nes[name]),
                sr=math.nan if sr.mean is None else sr.mean,
                sr_lo=sr.lo,
                sr_hi=sr.hi,
                ne_m=float(np.mean(nes[name])),
                ne_delta_m=math.nan if ne_delta.mean is None else ne_delta.mean,
                ne_delta_lo_m=ne_delta.lo,
                ne_delta_hi_m=ne_delta.hi,
            )
        )
    return rows


# --- outputs -------------------------------------------------------------------------------------


def waypoint_csv(rows: Sequence[WaypointRow]) -> str:
    """CSV of the waypoint table."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["parameter", "amount", "unit", "range_m", "error_xy_m", "error_3d_m", "in_view"])
    for r in rows:
        w.writerow(
            [
                r.parameter,
                r.amount,
                r.unit,
                r.range_m,
                f"{r.error_xy_m:.5f}",
                f"{r.error_3d_m:.5f}",
                int(r.in_view),
            ]
        )
    return buf.getvalue()


def markdown_tables(
    rows: Sequence[WaypointRow], episodes: Sequence[EpisodeRow] | None, scene: str = ""
) -> str:
    """Markdown: waypoint error (cm, horizontal) per parameter and range; episode SR / NE."""
    ranges = sorted({r.range_m for r in rows})
    params = list(dict.fromkeys((r.parameter, r.amount, r.unit) for r in rows))
    head = "| parameter | error | " + " | ".join(f"at {g:g} m (cm)" for g in ranges) + " |"
    lines = [
        "## Waypoint error, horizontal / 3D (cm; * = outside the image)",
        "",
        "A floor point straight ahead is seen by the true camera and deprojected with its "
        "true depth by the believed one. Horizontal is what the follower walks to.",
        "",
        head,
        "|---|---:|" + "---:|" * len(ranges),
    ]
    for p, a, u in params:
        cells = []
        for g in ranges:
            r = next(x for x in rows if (x.parameter, x.amount, x.range_m) == (p, a, g))
            cells.append(
                f"{100 * r.error_xy_m:.1f} / {100 * r.error_3d_m:.1f}{'' if r.in_view else '*'}"
            )
        lines.append(f"| {p} | {a:+g} {u} | " + " | ".join(cells) + " |")
    if episodes:
        lines += ["", *episode_markdown(episodes, scene)]
    return "\n".join(lines) + "\n"


def _interval(lo: float | None, hi: float | None, fmt: str) -> str:
    return "" if lo is None or hi is None else f" [{lo:{fmt}}, {hi:{fmt}}]"


def episode_markdown(episodes: Sequence[EpisodeRow], scene: str = "") -> list[str]:
    """Markdown lines of the episode table: SR and the paired NE change with 95% intervals."""
    lines = [
        f"## Teacher episodes ({scene}, {episodes[0].episodes} per row; true mounts rendered, "
        "believed mounts deprojected)",
        "",
        "NE change: this row's NE minus the baseline's, episode by episode (paired); "
        "[95% bootstrap interval]. An interval that holds 0 is no measurable effect.",
        "",
        "| believed error | SR | NE (m) | NE change (m) |",
        "|---|---:|---:|---:|",
    ]
    for e in episodes:
        label = f"{e.parameter} {e.amount:+g} {e.unit}"
        if e.parameter == "none":
            label = "none (baseline)"
        sr = f"{e.sr:.2f}{_interval(e.sr_lo, e.sr_hi, '.2f')}"
        change = (
            "-"
            if e.parameter == "none"
            else f"{e.ne_delta_m:+.2f}{_interval(e.ne_delta_lo_m, e.ne_delta_hi_m, '+.2f')}"
        )
        lines.append(f"| {label} | {sr} | {e.ne_m:.2f} | {change} |")
    return lines


def plot_png(rows: Sequence[WaypointRow], *, width: int = 900, height: int = 480) -> np.ndarray:
    """Grouped bar chart (RGB uint8): horizontal waypoint error (cm) per parameter, one bar per
    range. Drawn with OpenCV (no matplotlib dependency)."""
    ranges = sorted({r.range_m for r in rows})
    params = list(dict.fromkeys((r.parameter, r.amount, r.unit) for r in rows))
    vals = np.array(
        [
            [
                100
                * next(
                    x.error_xy_m for x in rows if (x.parameter, x.amount, x.range_m) == (p, a, g)
                )
                for g in ranges
            ]
            for p, a, _ in params
        ]
    )
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 40, 70
    vmax = max(float(np.nanmax(vals)) * 1.1, 1e-3) if vals.size else 1.0
    ph, pw = height - top - bottom, width - left - right
    font = cv2.FONT_HERSHEY_SIMPLEX
    colors = [(70, 130, 180), (230, 150, 40), (200, 60, 60), (60, 160, 90)]
    for i in range(6):
        v = vmax * i / 5
        y = int(top + ph - ph * v / vmax)
        cv2.line(img, (left, y), (width - right, y), (225, 225, 225), 1)
        cv2.putText(img, f"{v:.1f}", (5, y + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    group = pw / max(len(params), 1)
    bar = group * 0.8 / max(len(ranges), 1)
    for i, (p, a, u) in enumerate(params):
        x0 = left + i * group + group * 0.1
        for j in range(len(ranges)):
            h = ph * vals[i, j] / vmax
            xa = int(x0 + j * bar)
            cv2.rectangle(
                img,
                (xa, int(top + ph - h)),
                (int(xa + bar - 2), top + ph),
                colors[j % len(colors)],
                -1,
            )
        cv2.putText(img, p, (int(x0), top + ph + 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(
            img, f"{a:+g}{u}", (int(x0), top + ph + 36), font, 0.35, (80, 80, 80), 1, cv2.LINE_AA
        )
    cv2.line(img, (left, top + ph), (width - right, top + ph), (0, 0, 0), 1)
    cv2.putText(
        img,
        "waypoint error (cm, horizontal) per believed-parameter error",
        (left, 24),
        font,
        0.55,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    for j, g in enumerate(ranges):
        x = width - right - 90 * (len(ranges) - j)
        cv2.rectangle(img, (x, height - 22), (x + 14, height - 8), colors[j % len(colors)], -1)
        cv2.putText(img, f"{g:g} m", (x + 18, height - 10), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return img


# --- the docs' table -------------------------------------------------------------------------

DOC_BEGIN = "<!-- sensitivity:begin -->"
DOC_END = "<!-- sensitivity:end -->"


def read_doc_with_markers(path: str | Path) -> str:
    """A Markdown file that holds one :data:`DOC_BEGIN` ... :data:`DOC_END` block (ConfigError
    naming the file otherwise)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"--update-doc {path}: cannot read it ({exc.strerror})") from None
    begin, end = text.count(DOC_BEGIN), text.count(DOC_END)
    if begin != 1 or end != 1 or text.index(DOC_BEGIN) > text.index(DOC_END):
        raise ConfigError(
            f"--update-doc {path}: needs one line {DOC_BEGIN} followed by one line {DOC_END} "
            f"(found {begin} and {end})"
        )
    return text


def splice_markdown(doc: str, tables: str, command: str) -> str:
    """``doc`` with the text between its markers replaced by ``tables`` (the tool's own output,
    headings demoted one level) and the ``command`` that produced them."""
    lines = tables.splitlines()
    demoted = "\n".join("#" + line if line.startswith("#") else line for line in lines)
    head, rest = doc.split(DOC_BEGIN, 1)
    _, tail = rest.split(DOC_END, 1)
    body = f"\n<!-- generated by: {command} (do not edit by hand) -->\n\n{demoted.strip()}\n\n"
    return head + DOC_BEGIN + body + DOC_END + tail
