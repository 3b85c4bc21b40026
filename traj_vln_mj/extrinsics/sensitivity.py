"""``sensitivity``: what a mount or intrinsics error costs, in waypoint metres and in episodes.

Waypoint error (numeric, through :func:`traj_vln_mj.geometry.deproject_pixels`): a floor point at
range ``r`` metres straight ahead of the base is projected with the TRUE camera (mount + K) to a
pixel and its true z-depth, then deprojected with the BELIEVED camera (one parameter perturbed);
the error is the distance between the believed and true points: horizontal (what the follower
walks to) and 3D. A point outside the true image is still computed (the ray geometry holds) and
flagged ``in_view = False``.

Episode effect: teacher episodes on a shipped scene with the sim rendering the true mounts and the
robot deprojecting with the believed ones (``run_episode(..., believed_mounts=...)``): SR and NE
per perturbation against the unperturbed baseline.
"""

# ruff: noqa: N802, N806, N815 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.extrinsics.mount_edit import PARAMETERS, perturbed_mount
from traj_vln_mj.geometry import (
    deproject_pixels,
    in_image,
    invert_transform,
    project_points,
    transform_points,
)
from traj_vln_mj.robot import CameraMount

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
    """Teacher episodes with one believed perturbation: mean SR, NE (m) over the episodes."""

    parameter: str
    amount: float
    unit: str
    episodes: int
    sr: float
    ne_m: float
    ne_delta_m: float


def episode_effects(
    scene_name: str,
    camera: str,
    mounts: Mapping[str, CameraMount],
    amounts: Mapping[str, float],
    *,
    episodes: int = 2,
    max_calls: int = 40,
    seed: int = 0,
) -> list[EpisodeRow]:
    """Run ``episodes`` teacher episodes of ``scene_name`` per perturbation (and a baseline
    ``none`` row): the world renders ``mounts``; the robot deprojects with the perturbed ones."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    scene = load_scene(scene_name)
    eps = list(scene.episodes)[:episodes]
    if not eps:
        raise ConfigError(f"scene {scene_name!r} has no episodes")
    world = build_world(scene, mounts=dict(mounts), seed=seed)
    cfg = EpisodeConfig(max_calls=max_calls, seed=seed)
    rows: list[EpisodeRow] = []
    try:
        cases = [("none", 0.0)] + list(amounts.items())
        base_ne = None
        for name, amount in cases:
            believed = None
            if name != "none":
                delta = math.radians(amount) if PARAMETERS[name] == "rad" else float(amount)
                believed = dict(mounts)
                believed[camera] = perturbed_mount(mounts[camera], **{name: delta})
            srs, nes = [], []
            for ep in eps:
                planner = make_planner("teacher")
                try:
                    res = run_episode(
                        world, planner, cfg, episode=ep, believed_mounts=believed, video=False
                    )
                finally:
                    planner.close()
                srs.append(res.metrics.sr)
                nes.append(res.metrics.ne)
            ne = float(np.mean(nes))
            if base_ne is None:
                base_ne = ne
            rows.append(
                EpisodeRow(
                    parameter=name,
                    amount=float(amount),
                    unit=_unit(name) if name != "none" else "",
                    episodes=len(eps),
                    sr=float(np.mean(srs)),
                    ne_m=ne,
                    ne_delta_m=ne - base_ne,
                )
            )
    finally:
        world.close()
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
        lines += [
            "",
            f"## Teacher episodes ({scene}, {episodes[0].episodes} per row; true "
            "mounts rendered, believed mounts deprojected)",
            "",
            "| believed error | SR | NE (m) | NE change (m) |",
            "|---|---:|---:|---:|",
        ]
        for e in episodes:
            label = (
                "none (baseline)"
                if e.parameter == "none"
                else f"{e.parameter} {e.amount:+g} {e.unit}"
            )
            lines.append(f"| {label} | {e.sr:.2f} | {e.ne_m:.2f} | {e.ne_delta_m:+.2f} |")
    return "\n".join(lines) + "\n"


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
