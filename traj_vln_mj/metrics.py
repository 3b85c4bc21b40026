"""VLN-CE episode metrics (habitat-lab / VLN-CE definitions, success distance 3.0 m).

- NE: geodesic distance from the final position to the goal.
- SR: 1 if the agent called STOP and NE < success distance.
- OS: 1 if at any step the geodesic distance to the goal was < success distance.
- SPL: SR * d0 / max(d0, PL), d0 = geodesic start-goal distance, PL = executed path length.
- nDTW: exp(-DTW(P, R) / (|R| * success distance)) over Euclidean point distances.
- SDTW: SR * nDTW.

Positions are world metres (x, y) or (x, y, z); geodesics come from a callable so this module stays
pure (the episode passes the scene's walkable grid).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

SUCCESS_DISTANCE = 3.0


@dataclass(frozen=True, kw_only=True)
class EpisodeMetrics:
    """The VLN-CE measures plus bookkeeping of one episode."""

    ne: float
    os: float
    sr: float
    spl: float
    ndtw: float
    sdtw: float
    path_length: float
    geodesic_start_goal: float
    collisions: int
    planner_calls: int
    parse_failures: int
    wall_time_s: float
    sim_time_s: float
    called_stop: bool

    def as_dict(self) -> dict[str, float | int | bool]:
        """JSON-ready dict."""
        return asdict(self)


def path_length(path: np.ndarray) -> float:
    """Sum of Euclidean step lengths of an (N, D) path (metres)."""
    p = np.asarray(path, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def dtw_distance(path: np.ndarray, reference: np.ndarray) -> float:
    """Dynamic time warping cost between two (N, D) point sequences (Euclidean distances)."""
    p = np.asarray(path, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    cost = np.linalg.norm(p[:, None, :] - r[None, :, :], axis=2)
    acc = np.full((len(p) + 1, len(r) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(p) + 1):
        row_prev = acc[i - 1]
        row = acc[i]
        for j in range(1, len(r) + 1):
            row[j] = cost[i - 1, j - 1] + min(row_prev[j], row[j - 1], row_prev[j - 1])
    return float(acc[-1, -1])


def ndtw(
    path: np.ndarray, reference: np.ndarray, success_distance: float = SUCCESS_DISTANCE
) -> float:
    """Normalized DTW: ``exp(-DTW(P, R) / (|R| * success_distance))``."""
    r = np.asarray(reference)
    if len(r) == 0 or len(path) == 0:
        return 0.0
    return math.exp(-dtw_distance(path, r) / (len(r) * success_distance))


def compute_metrics(
    *,
    positions: np.ndarray,
    goal: np.ndarray,
    geodesic: Callable[[np.ndarray, np.ndarray], float],
    reference_path: np.ndarray | None,
    called_stop: bool,
    collisions: int = 0,
    planner_calls: int = 0,
    parse_failures: int = 0,
    wall_time_s: float = 0.0,
    sim_time_s: float = 0.0,
    success_distance: float = SUCCESS_DISTANCE,
) -> EpisodeMetrics:
    """Metrics of an executed path ``positions`` (N, 2|3) world metres, N >= 1, start first."""
    pos = np.asarray(positions, dtype=np.float64)
    goal_xy = np.asarray(goal, dtype=np.float64)[:2]
    dists = np.array([geodesic(p[:2], goal_xy) for p in pos])
    ne = float(dists[-1])
    d0 = float(dists[0])
    pl = path_length(pos[:, :2])
    sr = float(called_stop and ne < success_distance)
    os_ = float(np.any(dists < success_distance))
    spl = sr * d0 / max(d0, pl) if max(d0, pl) > 0 else sr
    ref = (
        np.asarray(reference_path, dtype=np.float64)[:, :2] if reference_path is not None else None
    )
    nd = ndtw(pos[:, :2], ref, success_distance) if ref is not None and len(ref) else 0.0
    return EpisodeMetrics(
        ne=ne,
        os=os_,
        sr=sr,
        spl=float(spl),
        ndtw=nd,
        sdtw=sr * nd,
        path_length=pl,
        geodesic_start_goal=d0,
        collisions=collisions,
        planner_calls=planner_calls,
        parse_failures=parse_failures,
        wall_time_s=wall_time_s,
        sim_time_s=sim_time_s,
        called_stop=called_stop,
    )
