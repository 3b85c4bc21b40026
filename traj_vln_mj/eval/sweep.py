"""The paper's Fig. 4 style sweep: SR and OS against waypoints executed per prediction.

``--sweep 1,2,4,8`` runs every episode once per value; :func:`sweep_points` pools the results per
split (all its scenes) and :func:`plot_sweep` draws SR and OS (percent, 95% bootstrap intervals as
error bars) against the setting with OpenCV (already a dependency; no matplotlib needed).
:func:`plot_summary` draws SR, NE, nDTW and collisions per scene and setting (``summary.png``,
written by every evaluation), so a saturated SR does not hide a difference.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.summary import ALL, GroupSummary, Interval, summarise
from traj_vln_mj.image_io import atomic_write_png


@dataclass(frozen=True)
class SweepPoint:
    """SR and OS of one split at one waypoints-per-call setting."""

    split: str
    waypoints_per_call: int
    n: int
    sr: Interval
    os: Interval


def sweep_points(rows: Sequence[GroupSummary]) -> list[SweepPoint]:
    """One point per (split, setting): the split's pooled row (or its only scene's row)."""
    by_split: dict[tuple[str, int], GroupSummary] = {}
    for row in rows:
        if row.split == ALL:
            continue
        key = (row.split, row.waypoints_per_call)
        if row.scene == ALL or key not in by_split:
            by_split[key] = row
    return [
        SweepPoint(split=s, waypoints_per_call=w, n=r.n, sr=r.metrics["sr"], os=r.metrics["os"])
        for (s, w), r in sorted(by_split.items())
    ]


def write_sweep_json(points: Sequence[SweepPoint], path: str | Path) -> Path:
    """The sweep as JSON (``points``; rates as fractions)."""
    return atomic_write_json(path, {"points": [asdict(pt) for pt in points]})


_COLORS = [
    (200, 90, 30),
    (40, 130, 240),
    (60, 160, 60),
    (40, 40, 200),
    (150, 80, 160),
    (30, 160, 170),
]  # BGR


def plot_sweep(
    points: Sequence[SweepPoint],
    path: str | Path,
    *,
    title: str = "SR and OS vs waypoints executed per prediction",
    size: tuple[int, int] = (900, 560),
) -> Path:
    """Draw the sweep to a PNG (x: settings evenly spaced; y: percent, 0-100)."""
    import cv2

    if not points:
        raise ConfigError("no sweep points to plot: the results hold no episode with metrics")
    width, height = size
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 80, 200, 50, 70
    x0, x1, y0, y1 = left, width - right, top, height - bottom
    settings = sorted({p.waypoints_per_call for p in points})
    splits = sorted({p.split for p in points})

    def px(w: int) -> int:
        if len(settings) == 1:
            return (x0 + x1) // 2
        return int(round(x0 + (x1 - x0) * settings.index(w) / (len(settings) - 1)))

    def py(v: float) -> int:
        return int(round(y1 - (y1 - y0) * float(np.clip(v, 0.0, 100.0)) / 100.0))

    font = cv2.FONT_HERSHEY_SIMPLEX
    grey, black = (200, 200, 200), (0, 0, 0)
    for v in range(0, 101, 20):
        cv2.line(img, (x0, py(v)), (x1, py(v)), grey, 1, cv2.LINE_AA)
        cv2.putText(img, f"{v}", (x0 - 40, py(v) + 5), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
    for w in settings:
        cv2.line(img, (px(w), y1), (px(w), y1 + 6), black, 1)
        cv2.putText(img, str(w), (px(w) - 6, y1 + 24), font, 0.55, black, 1, cv2.LINE_AA)
    cv2.putText(
        img,
        "waypoints executed per prediction",
        (x0 + (x1 - x0) // 2 - 150, height - 20),
        font,
        0.6,
        black,
        1,
        cv2.LINE_AA,
    )
    cv2.putText(img, "%", (x0 - 60, y0 + (y1 - y0) // 2), font, 0.6, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (x0, 30), font, 0.65, black, 1, cv2.LINE_AA)
    legend_y = y0 + 10
    k = 0
    for split in splits:
        pts = sorted((p for p in points if p.split == split), key=lambda p: p.waypoints_per_call)
        for metric, dashed in (("sr", False), ("os", True)):
            color = _COLORS[k % len(_COLORS)]
            k += 1
            xy = [
                (px(p.waypoints_per_call), getattr(p, metric))
                for p in pts
                if getattr(p, metric).mean is not None
            ]
            line = [(x, py(iv.mean * 100.0)) for x, iv in xy]
            for a, b in zip(line, line[1:], strict=False):
                _segment(img, a, b, color, dashed)
            for (x, iv), (_, y) in zip(xy, line, strict=True):
                if iv.lo is not None and iv.hi is not None:
                    ylo, yhi = py(iv.lo * 100.0), py(iv.hi * 100.0)
                    cv2.line(img, (x, ylo), (x, yhi), color, 1, cv2.LINE_AA)
                    cv2.line(img, (x - 5, ylo), (x + 5, ylo), color, 1, cv2.LINE_AA)
                    cv2.line(img, (x - 5, yhi), (x + 5, yhi), color, 1, cv2.LINE_AA)
                if dashed:
                    cv2.rectangle(img, (x - 4, y - 4), (x + 4, y + 4), color, -1)
                else:
                    cv2.circle(img, (x, y), 5, color, -1, cv2.LINE_AA)
            label = f"{metric.upper()} {split}"[:22]
            _segment(img, (x1 + 15, legend_y), (x1 + 45, legend_y), color, dashed)
            cv2.putText(img, label, (x1 + 52, legend_y + 5), font, 0.45, black, 1, cv2.LINE_AA)
            legend_y += 22
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_png(p, img, rgb=False)  # drawn in OpenCV's BGR


def _segment(
    img: np.ndarray, a: tuple[int, int], b: tuple[int, int], color: tuple[int, ...], dashed: bool
) -> None:
    import cv2

    if not dashed:
        cv2.line(img, a, b, color, 2, cv2.LINE_AA)
        return
    length = float(np.hypot(b[0] - a[0], b[1] - a[1]))
    n = max(1, int(length // 8))
    for i in range(0, n, 2):
        p0 = (int(a[0] + (b[0] - a[0]) * i / n), int(a[1] + (b[1] - a[1]) * i / n))
        p1 = (
            int(a[0] + (b[0] - a[0]) * min(n, i + 1) / n),
            int(a[1] + (b[1] - a[1]) * min(n, i + 1) / n),
        )
        cv2.line(img, p0, p1, color, 2, cv2.LINE_AA)


def sweep_records(records: Sequence[dict[str, Any]]) -> list[SweepPoint]:
    """Shortcut: records -> summary rows -> sweep points."""

    return sweep_points(summarise(records))


#: The panels of :func:`plot_summary`: (metric field, title, scale to the axis unit, unit).
SUMMARY_PANELS: tuple[tuple[str, str, float, str], ...] = (
    ("sr", "SR", 100.0, "%"),
    ("ne", "NE", 1.0, "m"),
    ("ndtw", "nDTW", 100.0, "%"),
    ("collisions", "collisions", 1.0, "per episode"),
)


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    """Round tick values covering [lo, hi] (about ``count`` of them)."""
    span = max(hi - lo, 1e-9)
    raw = span / max(1, count - 1)
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return np.arange(np.floor(lo / step) * step, hi + step * 0.5, step)


def plot_summary(
    rows: Sequence[GroupSummary],
    path: str | Path,
    *,
    panel_size: tuple[int, int] = (560, 340),
) -> Path:
    """SR, NE, nDTW and collisions per group (split/scene) and setting, as a 2 x 2 PNG.

    Each panel: one cluster per (split, scene) row group, one marker per waypoints-per-call setting
    (colour), the mean with its 95% bootstrap interval as an error bar; the y axis spans the data
    (not 0-100), so a saturated SR shows its flat row while NE, nDTW and collisions still separate
    the settings. Groups of one episode have no interval (a marker only).
    """
    import cv2

    if not rows:
        raise ConfigError("no summary rows to plot: the results hold no episode")
    groups: list[tuple[str, str]] = []
    for r in rows:
        if (r.split, r.scene) not in groups:
            groups.append((r.split, r.scene))
    settings = sorted({r.waypoints_per_call for r in rows})
    several_splits = len({s for s, _ in groups}) > 1
    labels = [f"{s}/{c}" if several_splits else c for s, c in groups]
    by_key = {(r.split, r.scene, r.waypoints_per_call): r for r in rows}
    pw, ph = panel_size
    legend_h = 40
    img = np.full((2 * ph + legend_h, 2 * pw, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    black = (0, 0, 0)
    for k, (name, title, scale, unit) in enumerate(SUMMARY_PANELS):
        ox, oy = (k % 2) * pw, legend_h + (k // 2) * ph
        left, right, top, bottom = 70, 20, 34, 60
        x0, x1, y0, y1 = ox + left, ox + pw - right, oy + top, oy + ph - bottom
        values = []
        for r in rows:
            iv = r.metrics.get(name)
            if iv is not None and iv.mean is not None:
                values += [v * scale for v in (iv.mean, iv.lo, iv.hi) if v is not None]
        lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
        pad = max(0.08 * (hi - lo), 0.05 * max(abs(hi), 1.0))
        lo, hi = lo - pad, hi + pad
        if name in ("sr", "ndtw"):  # rates: not below 0, at most one pad above 100
            lo, hi = max(lo, 0.0), min(hi, 100.0 + pad)
        elif values and min(values) >= 0:  # NE, collisions: not below 0
            lo = max(lo, 0.0)

        def py(v: float, lo=lo, hi=hi, y0=y0, y1=y1) -> int:
            return int(round(y1 - (y1 - y0) * (v - lo) / max(hi - lo, 1e-9)))

        top = 100.0 if name in ("sr", "ndtw") else hi
        for t in _nice_ticks(lo, hi):
            if lo <= t <= min(hi, top):
                cv2.line(img, (x0, py(t)), (x1, py(t)), (215, 215, 215), 1)
                cv2.putText(img, f"{t:g}", (ox + 8, py(t) + 5), font, 0.42, black, 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
        cv2.putText(img, f"{title} ({unit})", (x0, oy + 22), font, 0.6, black, 1, cv2.LINE_AA)
        width = (x1 - x0) / len(groups)
        for g, (split, scene) in enumerate(groups):
            cx = x0 + width * (g + 0.5)
            text = labels[g][:16]
            (tw, _), _ = cv2.getTextSize(text, font, 0.42, 1)
            cv2.putText(img, text, (int(cx - tw / 2), y1 + 20), font, 0.42, black, 1, cv2.LINE_AA)
            for j, w in enumerate(settings):
                row = by_key.get((split, scene, w))
                iv = row.metrics.get(name) if row is not None else None
                if iv is None or iv.mean is None:
                    continue
                x = int(round(cx + width * 0.6 * ((j + 0.5) / len(settings) - 0.5)))
                color = _COLORS[j % len(_COLORS)]
                if iv.lo is not None and iv.hi is not None:
                    ylo, yhi = py(iv.lo * scale), py(iv.hi * scale)
                    cv2.line(img, (x, ylo), (x, yhi), color, 2, cv2.LINE_AA)
                    cv2.line(img, (x - 5, ylo), (x + 5, ylo), color, 2, cv2.LINE_AA)
                    cv2.line(img, (x - 5, yhi), (x + 5, yhi), color, 2, cv2.LINE_AA)
                cv2.circle(img, (x, py(iv.mean * scale)), 5, color, -1, cv2.LINE_AA)
    x = 12
    cv2.putText(img, "waypoints per prediction:", (x, 26), font, 0.5, black, 1, cv2.LINE_AA)
    x += 230
    for j, w in enumerate(settings):
        cv2.circle(img, (x, 21), 6, _COLORS[j % len(_COLORS)], -1, cv2.LINE_AA)
        cv2.putText(img, str(w), (x + 10, 26), font, 0.5, black, 1, cv2.LINE_AA)
        x += 50
    cv2.putText(
        img, "mean and 95% bootstrap interval", (x + 20, 26), font, 0.5, black, 1, cv2.LINE_AA
    )
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_png(p, img, rgb=False)  # drawn in OpenCV's BGR
