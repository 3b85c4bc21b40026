"""The paper's Fig. 4 style sweep: SR and OS against waypoints executed per prediction.

``--sweep 1,2,4,8`` runs every episode once per value; :func:`sweep_points` pools the results per
split (all its scenes) and :func:`plot_sweep` draws SR and OS (percent, 95% bootstrap intervals as
error bars) against the setting with OpenCV (already a dependency; no matplotlib needed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.atomic import atomic_write_bytes, atomic_write_json
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.summary import ALL, GroupSummary, Interval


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
    ok, buf = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - PNG encoding of a uint8 image does not fail
        raise ConfigError(f"could not encode the sweep plot for {p}")
    return atomic_write_bytes(p, buf.tobytes())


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
    from traj_vln_mj.eval.summary import summarise

    return sweep_points(summarise(records))
