"""The CI gate of an evaluation: ``--min-sr``, ``--min-ndtw``, ``--min-spl``, ``--max-ne``.

Judged on the OVERALL group (every requested episode that has a result, all splits and scenes
pooled), separately for each ``waypoints_per_call`` setting of a sweep. An episode without metrics
(``status`` ``error`` or ``crashed``) counts as a failure: SR, SPL and nDTW 0, and NE its
start-to-goal geodesic distance (the robot is credited with standing still: ``start_geodesic_m``
of the result line) or, when that is unknown, infinite (so ``--max-ne`` is missed). Rates are
fractions (``--min-sr 0.8`` = 80 %), NE metres; the comparison is on the mean.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal

from traj_vln_mj.errors import ConfigError

#: A failed episode's value of each gated metric (NE: see :func:`failure_ne`).
FAILURE_VALUES = {"sr": 0.0, "spl": 0.0, "ndtw": 0.0}
_TITLES = {"sr": "SR", "spl": "SPL", "ndtw": "nDTW", "ne": "NE"}


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """Bounds a run must meet (None: not gated). Rates are fractions in [0, 1], NE metres."""

    min_sr: float | None = None
    min_ndtw: float | None = None
    min_spl: float | None = None
    max_ne: float | None = None

    def __post_init__(self) -> None:
        for name in ("min_sr", "min_ndtw", "min_spl"):
            value = getattr(self, name)
            if value is not None and not 0.0 <= value <= 1.0:
                raise ConfigError(
                    f"--{name.replace('_', '-')} {value:g}: expected a fraction in [0, 1] "
                    "(0.8 = 80 %)"
                )
        if self.max_ne is not None and not (self.max_ne >= 0.0 and math.isfinite(self.max_ne)):
            raise ConfigError(f"--max-ne {self.max_ne:g}: expected metres >= 0")

    def bounds(self) -> list[tuple[str, Literal["min", "max"], float]]:
        """(metric, "min" | "max", value) of every bound that is set."""
        out: list[tuple[str, Literal["min", "max"], float]] = []
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                kind, metric = f.name.split("_", 1)
                out.append((metric, kind, float(value)))  # type: ignore[arg-type]
        return out


@dataclass(frozen=True)
class Miss:
    """One bound not met, on the overall group of one ``waypoints_per_call`` setting."""

    metric: str
    kind: Literal["min", "max"]
    threshold: float
    value: float
    waypoints_per_call: int
    episodes: int
    failed: int

    @property
    def by(self) -> float:
        """How far the mean is on the wrong side of the bound (positive; metres or fraction)."""
        return self.threshold - self.value if self.kind == "min" else self.value - self.threshold

    def describe(self) -> str:
        """One line, e.g. ``SR 0.700 < --min-sr 0.800 (short by 0.100) ...``."""
        title = _TITLES[self.metric]
        op = "<" if self.kind == "min" else ">"
        word = "short by" if self.kind == "min" else "over by"
        unit = " m" if self.metric == "ne" else ""
        failed = f", {self.failed} failed counted as failures" if self.failed else ""
        return (
            f"{title} {self.value:.3f}{unit} {op} --{self.kind}-{self.metric} "
            f"{self.threshold:g}{unit} ({word} {self.by:.3f}{unit}; {self.episodes} episodes"
            f"{failed}; waypoints per call {self.waypoints_per_call})"
        )


def failure_ne(record: dict[str, Any]) -> float:
    """NE (m) a failed episode counts with: its start geodesic when recorded, else infinity."""
    d = record.get("start_geodesic_m")
    return float(d) if d is not None and math.isfinite(float(d)) else math.inf


def gated_value(record: dict[str, Any], metric: str) -> float:
    """``metric`` of one result line, failed episodes counted as failures (module doc)."""
    metrics = record.get("metrics") if record.get("status") == "ok" else None
    if metrics and metrics.get(metric) is not None:
        return float(metrics[metric])
    return failure_ne(record) if metric == "ne" else FAILURE_VALUES[metric]


def check_thresholds(records: Iterable[dict[str, Any]], thresholds: Thresholds) -> list[Miss]:
    """Every bound of ``thresholds`` the records miss (empty: the gate passes)."""
    groups: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault(int(r["waypoints_per_call"]), []).append(r)
    misses: list[Miss] = []
    if not groups:  # nothing finished: a gate must not pass on no evidence
        return [Miss(m, k, b, math.nan, 0, 0, 0) for m, k, b in thresholds.bounds()]
    for wpc in sorted(groups):
        recs = groups[wpc]
        failed = sum(1 for r in recs if r.get("status") != "ok" or not r.get("metrics"))
        for metric, kind, bound in thresholds.bounds():
            value = _mean([gated_value(r, metric) for r in recs])
            if (kind == "min" and value < bound) or (kind == "max" and value > bound):
                misses.append(Miss(metric, kind, bound, value, wpc, len(recs), failed))
    return misses


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values) if values else math.nan


__all__ = ["FAILURE_VALUES", "Miss", "Thresholds", "check_thresholds", "failure_ne", "gated_value"]
