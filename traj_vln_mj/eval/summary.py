"""Summaries of a results file: mean and 95% interval of the VLN-CE measures per split and scene.

Groups are ``(split, scene, waypoints_per_call)``; a split with several scenes also gets a pooled
``scene = "all"`` row, and several splits an ``("all", "all")`` row. Intervals are percentile
bootstrap intervals (2000 resamples of the episodes, fixed generator seed, so a summary is
reproducible); a group of one episode has no interval (``lo`` = ``hi`` = None).

Episodes that failed (``error``) or whose worker crashed (``crashed``) have no metrics: they are
counted in ``failed`` and left out of the means (a row with failures is marked on screen).

Each group also says how its measures were computed (``measures``: the distinct ``dtw`` and
``path_sampling_m`` values its episodes' metrics record, ``"unrecorded"`` for results that predate
them; ``path_sampling_m`` None = every control period's position); the table's note names them.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.atomic import atomic_write_json

#: The summarised measures: (record field, column title, scale for the table, decimals).
METRICS: tuple[tuple[str, str, float, int], ...] = (
    ("ne", "NE", 1.0, 2),
    ("os", "OS", 100.0, 1),
    ("sr", "SR", 100.0, 1),
    ("spl", "SPL", 100.0, 1),
    ("ndtw", "nDTW", 100.0, 1),
    ("sdtw", "SDTW", 100.0, 1),
    ("collisions", "Coll", 1.0, 1),
)
#: Per-call truth measures (``{"mean", "max"}`` per episode, None when it has none): a group
#: gets the mean of its episodes' means (with its interval) and ``NAME_max``, the largest max.
CALL_MEASURES = ("waypoint_error_m", "turn_error_deg", "turn_overshoot_deg", "stop_overshoot_m")
#: The metrics fields saying how the measures were computed (see traj_vln_mj.metrics).
MEASURE_SETTINGS = ("dtw", "path_sampling_m")
UNRECORDED = "unrecorded"
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
ALL = "all"


@dataclass(frozen=True)
class Interval:
    """Mean and 95% interval of one measure over a group (``lo``/``hi`` None for n < 2)."""

    mean: float | None
    lo: float | None
    hi: float | None


@dataclass(frozen=True)
class GroupSummary:
    """One row: a split, a scene (or ``all``), a waypoints-per-call setting."""

    split: str
    scene: str
    waypoints_per_call: int
    n: int
    failed: int
    metrics: dict[str, Interval]
    measures: dict[str, list[Any]] = field(default_factory=dict)
    """Distinct values of each :data:`MEASURE_SETTINGS` field over the group's episodes."""


def mean_interval(
    values: Sequence[float],
    *,
    confidence: float = 0.95,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> Interval:
    """Mean and percentile-bootstrap interval of ``values``."""
    x = np.asarray([v for v in values if v is not None and math.isfinite(float(v))], float)
    if len(x) == 0:
        return Interval(None, None, None)
    mean = float(x.mean())
    if len(x) < 2:
        return Interval(mean, None, None)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(x), size=(resamples, len(x)))
    means = x[idx].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return Interval(mean, float(lo), float(hi))


def _summarise(split: str, scene: str, wpc: int, records: list[dict[str, Any]]) -> GroupSummary:
    ok = [r for r in records if r.get("status") == "ok" and r.get("metrics")]
    metrics = {
        name: mean_interval(
            [float(r["metrics"][name]) for r in ok if r["metrics"].get(name) is not None]
        )
        for name, *_ in METRICS
    }
    for name in CALL_MEASURES:
        stats = [r["metrics"][name] for r in ok if isinstance(r["metrics"].get(name), dict)]
        metrics[name] = mean_interval([v["mean"] for v in stats])
        worst = max((v["max"] for v in stats), default=None)
        metrics[f"{name}_max"] = Interval(worst, None, None)
    return GroupSummary(
        split=split,
        scene=scene,
        waypoints_per_call=wpc,
        n=len(ok),
        failed=len(records) - len(ok),
        metrics=metrics,
        measures={
            key: sorted({r["metrics"].get(key, UNRECORDED) for r in ok}, key=str)
            for key in MEASURE_SETTINGS
        },
    )


def summarise(records: Iterable[dict[str, Any]]) -> list[GroupSummary]:
    """Rows per (split, scene, waypoints_per_call), pooled rows after them (see module doc)."""
    recs = list(records)
    groups: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    for r in recs:
        wpc = int(r["waypoints_per_call"])
        groups.setdefault((str(r["split"]), str(r["scene"]), wpc), []).append(r)
        groups.setdefault((str(r["split"]), ALL, wpc), []).append(r)
        groups.setdefault((ALL, ALL, wpc), []).append(r)
    rows: list[GroupSummary] = []
    splits = {k[0] for k in groups if k[0] != ALL}
    for key in sorted(groups, key=lambda k: (k[0] == ALL, k[0], k[2], k[1] == ALL, k[1])):
        split, scene, wpc = key
        if split == ALL and len(splits) < 2:
            continue
        if (
            split != ALL
            and scene == ALL
            and len({k[1] for k in groups if k[0] == split and k[1] != ALL}) < 2
        ):
            continue
        rows.append(_summarise(split, scene, wpc, groups[key]))
    return rows


def _fmt(iv: Interval, scale: float, decimals: int) -> str:
    if iv.mean is None:
        return "-"
    text = f"{iv.mean * scale:.{decimals}f}"
    if iv.lo is not None and iv.hi is not None:
        text += f" [{iv.lo * scale:.{decimals}f},{iv.hi * scale:.{decimals}f}]"
    return text


def format_table(rows: Sequence[GroupSummary]) -> str:
    """A plain-text table: rates in percent, NE in metres, collisions per episode, 95% intervals."""
    head = ["split", "scene", "wpc", "n", "failed"] + [title for _, title, *_ in METRICS]
    body = [
        [
            row.split,
            row.scene,
            str(row.waypoints_per_call),
            str(row.n),
            f"{row.failed}!" if row.failed else "0",
        ]
        + [_fmt(row.metrics[name], scale, dec) for name, _, scale, dec in METRICS]
        for row in rows
    ]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    lines = [
        "  ".join(
            c.ljust(w) if i < 2 else c.rjust(w)
            for i, (c, w) in enumerate(zip(r, widths, strict=True))
        ).rstrip()
        for r in [head, *body]
    ]
    lines.insert(1, "-" * len(lines[0]))
    note = (
        "NE m; OS SR SPL nDTW SDTW %; Coll per episode; mean [95% bootstrap interval]; "
        "wpc = waypoints executed per prediction"
    )
    note += "; " + measures_note(rows)
    if any(r.failed for r in rows):
        note += "; failed! = episodes without metrics, left out of the means"
    return "\n".join([*lines, note])


def measures_note(rows: Sequence[GroupSummary]) -> str:
    """How the rows' measures were computed, e.g. ``DTW fastdtw, path sampled every 0.25 m``."""

    def values(key: str) -> list[Any]:
        return sorted({v for row in rows for v in row.measures.get(key, [])}, key=str)

    def sampling(v: Any) -> str:
        if v is None:
            return "every control period"
        return UNRECORDED if v == UNRECORDED else f"every {float(v):g} m"

    dtw = ", ".join(str(v) for v in values("dtw")) or "-"
    samplings = ", ".join(sampling(v) for v in values("path_sampling_m")) or "-"
    return f"VLN-CE measures, DTW {dtw}, path sampled {samplings}"


def summary_json(rows: Sequence[GroupSummary]) -> dict[str, Any]:
    """JSON-ready summary (``groups`` list; each metric {mean, lo, hi} in its own units)."""
    return {
        "interval": f"95% percentile bootstrap, {BOOTSTRAP_RESAMPLES} resamples, "
        f"seed {BOOTSTRAP_SEED}",
        "measures": measures_note(rows),
        "groups": [
            {
                **{k: v for k, v in asdict(row).items() if k != "metrics"},
                "metrics": {name: asdict(iv) for name, iv in row.metrics.items()},
            }
            for row in rows
        ],
    }


def write_summary(rows: Sequence[GroupSummary], path: str | Path) -> Path:
    """Write :func:`summary_json` atomically to ``path``."""
    return atomic_write_json(path, summary_json(rows), sort_keys=True)
