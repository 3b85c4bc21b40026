"""The profile sweep's summary: SR and NE over response-profile draws, per episode and per scene.

``eval --profile-sweep N`` runs every episode under the response-profile draws ``0 .. N-1``
(:mod:`traj_vln_mj.control.profile_ranges`; each record carries its ``profile`` index). Per
episode, the SR and NE of its N runs give the minimum SR, the maximum NE and their spread (max -
min over the profiles); per scene the same over the scene's SR and NE (means over its episodes)
under each profile; the **worst-profile SR** is the minimum over profiles of the SR over all
episodes. A failed or crashed run counts SR 0 and NE its start geodesic (None when unknown), as
the thresholds count it (:mod:`traj_vln_mj.eval.thresholds`).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from traj_vln_mj.image_io import atomic_write_png

#: The ``episode`` column of a scene's row.
SCENE_ROW = "(scene)"


class SweepRow(NamedTuple):
    """SR (fraction) and NE (m) extremes over the profiles of one episode or scene."""

    scene: str
    episode: str
    profiles: int
    sr_min: float
    sr_max: float
    ne_min: float | None
    ne_max: float | None

    @property
    def sr_spread(self) -> float:
        """max - min SR over the profiles."""
        return self.sr_max - self.sr_min

    @property
    def ne_spread(self) -> float | None:
        """max - min NE (m) over the profiles."""
        return None if self.ne_max is None else self.ne_max - self.ne_min


class WorstProfile(NamedTuple):
    """The profile with the lowest SR over all episodes, and that SR (fraction)."""

    profile: int
    sr: float
    episodes: int


def _sr_ne(record: dict[str, Any]) -> tuple[float, float | None]:
    metrics = record.get("metrics") or {}
    if record.get("status") == "ok" and metrics.get("sr") is not None:
        ne = metrics.get("ne")
        return float(metrics["sr"]), None if ne is None else float(ne)
    geodesic = record.get("start_geodesic_m")
    return 0.0, None if geodesic is None else float(geodesic)


def _row(scene: str, episode: str, by_profile: dict[int, list[tuple]]) -> SweepRow:
    srs = [float(np.mean([sr for sr, _ in runs])) for runs in by_profile.values()]
    nes = []
    for runs in by_profile.values():
        values = [ne for _, ne in runs if ne is not None]
        if values:
            nes.append(float(np.mean(values)))
    return SweepRow(
        scene,
        episode,
        len(by_profile),
        min(srs),
        max(srs),
        min(nes) if nes else None,
        max(nes) if nes else None,
    )


def sweep_rows(records: Sequence[dict[str, Any]]) -> list[SweepRow]:
    """One row per episode (scene, episode id), then one per scene (``episode = (scene)``)."""
    episodes: dict[tuple[str, str], dict[int, list[tuple]]] = defaultdict(lambda: defaultdict(list))
    scenes: dict[str, dict[int, list[tuple]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.get("profile") is None:
            continue
        outcome = _sr_ne(r)
        p = int(r["profile"])
        episodes[(str(r["scene"]), str(r["episode_id"]))][p].append(outcome)
        scenes[str(r["scene"])][p].append(outcome)
    rows = [_row(s, e, episodes[(s, e)]) for s, e in sorted(episodes)]
    return rows + [_row(s, SCENE_ROW, scenes[s]) for s in sorted(scenes)]


def worst_profile(records: Sequence[dict[str, Any]]) -> WorstProfile | None:
    """The minimum over profiles of the SR over all episodes (None without profile records)."""
    by_profile: dict[int, list[float]] = defaultdict(list)
    for r in records:
        if r.get("profile") is not None:
            by_profile[int(r["profile"])].append(_sr_ne(r)[0])
    if not by_profile:
        return None
    p = min(by_profile, key=lambda k: (float(np.mean(by_profile[k])), k))
    return WorstProfile(p, float(np.mean(by_profile[p])), len(by_profile[p]))


def _num(value: float | None, scale: float = 1.0, decimals: int = 2) -> str:
    return "-" if value is None else f"{value * scale:.{decimals}f}"


def format_sweep_table(rows: Sequence[SweepRow], worst: WorstProfile | None) -> str:
    """The table: per episode and scene SR min / max / spread (%), NE max / min / spread (m)."""
    head = ("scene", "episode", "profiles", "SR min", "SR max", "SR spread", "NE max", "NE min")
    head = (*head, "NE spread")
    body = [
        (
            r.scene,
            r.episode,
            str(r.profiles),
            _num(r.sr_min, 100.0, 1),
            _num(r.sr_max, 100.0, 1),
            _num(r.sr_spread, 100.0, 1),
            _num(r.ne_max),
            _num(r.ne_min),
            _num(r.ne_spread),
        )
        for r in rows
    ]
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(head)
    ]

    def line(cells) -> str:
        return "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()

    lines = [line(head)]
    lines.append("-" * len(lines[0]))
    lines += [line(b) for b in body]
    if worst is not None:
        lines.append(
            f"worst-profile SR {100 * worst.sr:.1f}% (profile {worst.profile}, "
            f"{worst.episodes} episodes); SR %, NE m; min / max / spread over the profiles"
        )
    return "\n".join(lines)


def plot_sweep_panel(
    rows: Sequence[SweepRow], worst: WorstProfile | None, *, width: int = 1120, height: int = 300
) -> np.ndarray:
    """An RGB panel: per scene the SR range (min-max over profiles, %) and the NE range (m), as
    bars, with the worst-profile SR in the title."""
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    scenes = [r for r in rows if r.episode == SCENE_ROW]
    title = "profile sweep: per scene min-max over profiles"
    if worst is not None:
        title += f"; worst-profile SR {100 * worst.sr:.1f}% (profile {worst.profile})"
    cv2.putText(img, title, (12, 24), font, 0.55, black, 1, cv2.LINE_AA)
    ne_top = max([r.ne_max for r in scenes if r.ne_max is not None] + [0.5])
    pw = width // 2
    for k, (name, top) in enumerate((("SR (%)", 100.0), ("NE (m)", ne_top))):
        ox = k * pw
        x0, x1, y0, y1 = ox + 60, ox + pw - 20, 50, height - 50
        cv2.rectangle(img, (x0, y0), (x1, y1), black, 1)
        cv2.putText(img, name, (x0, y0 - 6), font, 0.5, black, 1, cv2.LINE_AA)
        for frac in (0.0, 0.5, 1.0):
            y = int(y1 - (y1 - y0) * frac)
            label = f"{top * frac:g}" if k == 0 else f"{top * frac:.2f}"
            cv2.putText(img, label, (ox + 6, y + 5), font, 0.4, black, 1, cv2.LINE_AA)
        n = max(1, len(scenes))
        for i, r in enumerate(scenes):
            lo, hi = (r.sr_min * 100, r.sr_max * 100) if k == 0 else (r.ne_min, r.ne_max)
            cx = int(x0 + (x1 - x0) * (i + 0.5) / n)
            cv2.putText(img, r.scene[:14], (cx - 45, y1 + 18), font, 0.4, black, 1, cv2.LINE_AA)
            if lo is None or hi is None:
                continue
            ylo = int(y1 - (y1 - y0) * lo / max(top, 1e-9))
            yhi = int(y1 - (y1 - y0) * hi / max(top, 1e-9))
            cv2.rectangle(img, (cx - 12, yhi), (cx + 12, max(ylo, yhi + 2)), (200, 120, 40), -1)
    return img


def append_sweep_panel(
    summary_png: str | Path, rows: Sequence[SweepRow], worst: WorstProfile | None
) -> Path:
    """Add the profile-sweep panel under the plot in ``summary_png`` (rewritten atomically)."""
    import cv2

    path = Path(summary_png)
    top = cv2.imread(str(path), cv2.IMREAD_COLOR)
    width = top.shape[1] if top is not None else 1120
    panel = plot_sweep_panel(rows, worst, width=width)
    img = panel if top is None else np.vstack([top, panel])
    return atomic_write_png(path, img, rgb=False)  # OpenCV's BGR, as read


__all__ = [
    "SCENE_ROW",
    "SweepRow",
    "WorstProfile",
    "append_sweep_panel",
    "format_sweep_table",
    "plot_sweep_panel",
    "sweep_rows",
    "worst_profile",
]
