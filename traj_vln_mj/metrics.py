"""VLN-CE's episode measures, computed exactly as VLN-CE computes them on the positions given.

VLN-CE (``habitat_extensions/measures.py`` plus habitat-lab's ``DistanceToGoal``, ``Success`` and
``SPL``) resets its measures at the start position and updates them after every action. This module
replays that update loop over ``positions``:

- ``positions[0]`` is the start (reset: the start-goal geodesic ``d0`` is measured there), and the
  measures are then updated at every ``positions[i]``, ``i >= 0``. So the start is the first logged
  location, as in a VLN-CE episode whose first action leaves the agent in place (a turn), and as the
  reference path's first point. No resampling happens here: the caller decides how the executed
  path is sampled (the episode loop resamples it every 0.25 m, a VLN-CE forward step; see
  :class:`MetricsConfig`).
- NE (``distance_to_goal``): geodesic distance to the goal, recomputed only when the position moved
  (``not np.allclose(previous, current, atol=1e-4)``, habitat's threshold, relative tolerance
  included); otherwise the previous value is kept.
- SR (``success``): STOP called and NE < success distance (3.0 m).
- OS (``oracle_success``): at some update the geodesic distance (no movement threshold) was
  < success distance.
- PL (``path_length``): sum of Euclidean steps between consecutive positions.
- SPL: ``SR * d0 / max(d0, PL)``.
- nDTW: ``exp(-DTW(L, R) / (|R| * success distance))``, ``L`` the positions with consecutive
  exact duplicates dropped (VLN-CE appends a position only when it differs from the last one),
  ``R`` the reference path, point distance Euclidean. DTW is ``fastdtw`` (radius 1), VLN-CE's
  default (``FDTW: True``), or exact DTW (VLN-CE's ``FDTW: False``, the ``dtw`` package): see
  :class:`DtwMethod`.
- SDTW: ``nDTW`` when STOP was called and the geodesic distance at the last position (no movement
  threshold, as VLN-CE's SDTW measures it) is < success distance, else 0.

Deliberate differences from VLN-CE:

- A start on the goal with no motion (``d0 = PL = 0``): VLN-CE's SPL is ``0 / 0`` (NaN or an
  exception); here SPL = SR (1.0 when STOP was called there).
- No reference path (``None`` or empty): VLN-CE has always one; here nDTW = SDTW = 0.
- Positions are planar: the measures use the (x, y) floor coordinates (columns 0 and 1). VLN-CE's
  agent moves at a constant height, so its 3-D distances equal these.

Positions are world metres; geodesics come from a callable so this module stays pure (the episode
passes the scene's walkable grid).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from enum import StrEnum

import numpy as np
from fastdtw import fastdtw

from traj_vln_mj.errors import ConfigError

SUCCESS_DISTANCE = 3.0
#: habitat-lab's DistanceToGoal recomputes the geodesic only past this movement (np.allclose atol).
MOVE_ATOL = 1e-4
#: The executed-path sampling the episode loop uses (metres of arc length): a VLN-CE forward step.
PATH_SAMPLING_M = 0.25
FASTDTW_RADIUS = 1


class DtwMethod(StrEnum):
    """How nDTW's DTW is computed."""

    FASTDTW = "fastdtw"
    """The ``fastdtw`` package, radius 1, Euclidean: VLN-CE's default (``FDTW: True``)."""
    EXACT = "exact"
    """Exact DTW (full cost matrix): VLN-CE's ``FDTW: False`` (the ``dtw`` package)."""


def dtw_method(name: str | DtwMethod) -> DtwMethod:
    """The :class:`DtwMethod` called ``name``; ConfigError naming the valid ones otherwise."""
    try:
        return DtwMethod(name)
    except ValueError:
        valid = ", ".join(m.value for m in DtwMethod)
        raise ConfigError(f"dtw {name!r} is not one of {valid}") from None


@dataclass(frozen=True, kw_only=True)
class MetricsConfig:
    """How an episode is measured (recorded in ``metrics.json`` and an eval run's identity)."""

    dtw: DtwMethod = DtwMethod.FASTDTW
    path_sampling_m: float | None = PATH_SAMPLING_M
    """Arc-length spacing (m) the episode resamples the executed base path to before measuring;
    None: every control period's position (consecutive duplicates are dropped either way)."""
    success_distance: float = SUCCESS_DISTANCE

    def __post_init__(self) -> None:
        object.__setattr__(self, "dtw", dtw_method(self.dtw))
        if self.path_sampling_m is not None and not self.path_sampling_m > 0:
            raise ConfigError(f"path_sampling_m must be > 0 m or None, got {self.path_sampling_m}")
        if not self.success_distance > 0:
            raise ConfigError(f"success_distance must be > 0 m, got {self.success_distance}")

    def as_dict(self) -> dict[str, str | float | None]:
        """JSON-ready dict (``dtw`` as its string value)."""
        return {
            "dtw": self.dtw.value,
            "path_sampling_m": self.path_sampling_m,
            "success_distance": self.success_distance,
        }


@dataclass(frozen=True, kw_only=True)
class EpisodeMetrics:
    """The VLN-CE measures plus bookkeeping of one episode (``dtw`` / ``path_sampling_m``: how)."""

    ne: float
    os: float
    sr: float
    spl: float
    ndtw: float
    sdtw: float
    path_length: float
    geodesic_start_goal: float
    collisions: int
    #: Falls of the robot (a plant that can fall; the episode then ends as ``fell``).
    falls: int
    planner_calls: int
    parse_failures: int
    wall_time_s: float
    sim_time_s: float
    called_stop: bool
    dtw: str = DtwMethod.FASTDTW.value
    path_sampling_m: float | None = None
    #: Per-call truth measures, each ``{"mean": ..., "max": ...}`` over the calls that have one
    #: (None when none has): the waypoint placement error (m), the settled turn error and the
    #: peak overshoot past a turn's target (deg), the signed overshoot past a stop (m).
    waypoint_error_m: dict[str, float] | None = None
    turn_error_deg: dict[str, float] | None = None
    turn_overshoot_deg: dict[str, float] | None = None
    stop_overshoot_m: dict[str, float] | None = None

    def as_dict(self) -> dict[str, float | int | bool | str | None]:
        """JSON-ready dict."""
        return asdict(self)


def mean_max(values: Iterable[float | None]) -> dict[str, float] | None:
    """``{"mean": ..., "max": ...}`` of the non-None ``values``; None when there are none."""
    kept = [float(v) for v in values if v is not None]
    if not kept:
        return None
    return {"mean": float(np.mean(kept)), "max": float(np.max(kept))}


def path_length(path: np.ndarray) -> float:
    """Sum of Euclidean step lengths of an (N, D) path (metres)."""
    p = np.asarray(path, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def drop_repeats(positions: np.ndarray) -> np.ndarray:
    """The (N, D) positions without consecutive exact duplicates (VLN-CE's location log)."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    keep = np.concatenate([[True], np.any(p[1:] != p[:-1], axis=1)])
    return p[keep]


def _euclidean(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(b - a, ord=2))


def _fastdtw(p: np.ndarray, r: np.ndarray) -> float:
    return float(fastdtw(p, r, radius=FASTDTW_RADIUS, dist=_euclidean)[0])


def _exact_dtw(p: np.ndarray, r: np.ndarray) -> float:
    cost = np.linalg.norm(p[:, None, :] - r[None, :, :], axis=2)
    acc = np.full((len(p) + 1, len(r) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(p) + 1):
        row_prev = acc[i - 1]
        row = acc[i]
        for j in range(1, len(r) + 1):
            row[j] = cost[i - 1, j - 1] + min(row_prev[j], row[j - 1], row_prev[j - 1])
    return float(acc[-1, -1])


_DTW: dict[DtwMethod, Callable[[np.ndarray, np.ndarray], float]] = {
    DtwMethod.FASTDTW: _fastdtw,
    DtwMethod.EXACT: _exact_dtw,
}


def dtw_distance(
    path: np.ndarray, reference: np.ndarray, *, method: DtwMethod = DtwMethod.FASTDTW
) -> float:
    """DTW cost (metres) between two non-empty (N, D) point sequences, Euclidean point distance."""
    p = np.asarray(path, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    if len(p) == 0 or len(r) == 0:
        raise ConfigError(f"DTW needs two non-empty paths, got {len(p)} and {len(r)} points")
    return _DTW[dtw_method(method)](p, r)


def ndtw(
    path: np.ndarray,
    reference: np.ndarray,
    success_distance: float = SUCCESS_DISTANCE,
    *,
    method: DtwMethod = DtwMethod.FASTDTW,
) -> float:
    """Normalized DTW ``exp(-DTW(P, R) / (|R| * success_distance))`` of the sequences as given
    (no deduplication); 0.0 when either is empty."""
    r = np.asarray(reference)
    if len(r) == 0 or len(path) == 0:
        return 0.0
    return math.exp(-dtw_distance(path, r, method=method) / (len(r) * success_distance))


def distance_to_goal_log(positions: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """habitat's DistanceToGoal after each update: ``distances[i]`` (the geodesic at
    ``positions[i]``) where the position moved past :data:`MOVE_ATOL` since the last recomputation,
    else the value kept from then."""
    out = np.empty(len(positions))
    anchor = 0
    for i in range(len(positions)):
        if i > 0 and not np.allclose(positions[anchor], positions[i], atol=MOVE_ATOL):
            anchor = i
        out[i] = distances[anchor]
    return out


def compute_metrics(
    *,
    positions: np.ndarray,
    goal: np.ndarray,
    geodesic: Callable[[np.ndarray, np.ndarray], float],
    reference_path: np.ndarray | None,
    called_stop: bool,
    collisions: int = 0,
    falls: int = 0,
    planner_calls: int = 0,
    parse_failures: int = 0,
    wall_time_s: float = 0.0,
    sim_time_s: float = 0.0,
    dtw: DtwMethod = DtwMethod.FASTDTW,
    success_distance: float = SUCCESS_DISTANCE,
    path_sampling_m: float | None = None,
) -> EpisodeMetrics:
    """VLN-CE's measures of ``positions`` (N >= 1, (N, 2|3) world metres, start first; see the
    module doc). ``path_sampling_m`` is only recorded: how the caller sampled ``positions`` (None:
    as logged)."""
    method = dtw_method(dtw)
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or len(pos) == 0 or pos.shape[1] < 2:
        raise ConfigError(f"positions must be (N >= 1, 2 or 3) metres, got shape {pos.shape}")
    xy = pos[:, :2]
    sd = success_distance
    goal_xy = np.asarray(goal, dtype=np.float64)[:2]
    geo = np.array([float(geodesic(p, goal_xy)) for p in xy])
    dtg = distance_to_goal_log(xy, geo)
    ne = float(dtg[-1])
    d0 = float(dtg[0])
    pl = path_length(xy)
    sr = float(called_stop and ne < sd)
    os_ = float(np.any(geo < sd))
    spl = sr * d0 / max(d0, pl) if max(d0, pl) > 0 else sr
    ref = np.asarray(reference_path, dtype=np.float64) if reference_path is not None else None
    if ref is not None and len(ref):
        nd = ndtw(drop_repeats(xy), ref[:, :2], sd, method=method)
    else:
        nd = 0.0
    sdtw = nd if called_stop and geo[-1] < sd else 0.0
    return EpisodeMetrics(
        ne=ne,
        os=os_,
        sr=sr,
        spl=float(spl),
        ndtw=nd,
        sdtw=sdtw,
        path_length=pl,
        geodesic_start_goal=d0,
        collisions=collisions,
        falls=falls,
        planner_calls=planner_calls,
        parse_failures=parse_failures,
        wall_time_s=wall_time_s,
        sim_time_s=sim_time_s,
        called_stop=called_stop,
        dtw=method.value,
        path_sampling_m=path_sampling_m,
    )
