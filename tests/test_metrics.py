"""VLN-CE metrics: hand-computed values and a step-by-step transcription of VLN-CE's measures."""

import math

import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import resample_path
from traj_vln_mj.metrics import (
    DtwMethod,
    MetricsConfig,
    compute_metrics,
    drop_repeats,
    dtw_distance,
    ndtw,
    path_length,
)


def euclid(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))


def test_dtw_of_identical_paths_is_zero_and_ndtw_one():
    r = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    assert dtw_distance(r, r) == 0.0
    assert ndtw(r, r) == 1.0


def test_dtw_hand_computed():
    p = np.array([[0, 1], [1, 1], [2, 1]], dtype=float)
    r = np.array([[0, 0], [1, 0], [2, 0]], dtype=float)
    assert dtw_distance(p, r) == pytest.approx(3.0)
    assert ndtw(p, r) == pytest.approx(math.exp(-3.0 / (3 * 3.0)))


def test_success_needs_stop_and_distance():
    pos = np.array([[0, 0], [4, 0], [8, 0]], dtype=float)
    goal = np.array([9.0, 0.0])
    m = compute_metrics(
        positions=pos, goal=goal, geodesic=euclid, reference_path=pos, called_stop=True
    )
    assert (m.ne, m.sr, m.os) == (1.0, 1.0, 1.0)
    assert m.spl == pytest.approx(9.0 / 9.0 * 1.0 * min(1, 9.0 / 8.0))
    assert m.ndtw == 1.0 and m.sdtw == 1.0
    m2 = compute_metrics(
        positions=pos, goal=goal, geodesic=euclid, reference_path=pos, called_stop=False
    )
    assert m2.sr == 0.0 and m2.os == 1.0 and m2.sdtw == 0.0


def test_spl_penalises_detours_and_oracle_success_counts_any_step():
    pos = np.array([[0, 0], [0, 10], [10, 0], [0, 0]], dtype=float)
    goal = np.array([10.0, 0.0])
    m = compute_metrics(
        positions=pos, goal=goal, geodesic=euclid, reference_path=None, called_stop=True
    )
    assert m.sr == 0.0 and m.os == 1.0 and m.ndtw == 0.0
    pos2 = np.array([[0, 0], [0, 5], [9, 0]], dtype=float)
    m2 = compute_metrics(
        positions=pos2, goal=goal, geodesic=euclid, reference_path=None, called_stop=True
    )
    assert m2.sr == 1.0
    assert m2.spl == pytest.approx(10.0 / path_length(pos2))


# --- a step-by-step transcription of VLN-CE's measures (habitat-lab DistanceToGoal / Success / SPL,
# VLN-CE PathLength / OracleSuccess / NDTW / SDTW), run in habitat's frame (y up) -----------------


class _VlnCeEpisode:
    """VLN-CE's measure objects, reset at the start and updated once per agent position."""

    def __init__(self, geodesic, gt_locations, dtw_func, success_distance=3.0):
        self.geodesic = geodesic  # habitat xyz -> geodesic distance to the goal
        self.gt = gt_locations
        self.dtw_func = dtw_func
        self.sd = success_distance

    @staticmethod
    def _euclid(a, b):
        return np.linalg.norm(np.array(b) - np.array(a), ord=2)

    def reset(self, position):
        # DistanceToGoal.reset_metric -> update_metric
        self.dtg_prev = None
        self.dtg = None
        self._update_dtg(position)
        # SPL.reset_metric (d0 from DistanceToGoal), PathLength.reset_metric
        self.spl_prev = position
        self.spl_dist = 0.0
        self.d0 = self.dtg
        self.pl_prev = position
        self.pl = 0.0
        # OracleSuccess / NDTW / SDTW reset: no update
        self.oracle = 0
        self.ndtw_locations = []
        self.sdtw_locations = []
        self.ndtw = None
        self.sdtw = None

    def _update_dtg(self, position):
        if self.dtg_prev is None or not np.allclose(self.dtg_prev, position, atol=1e-4):
            self.dtg = self.geodesic(position)
            self.dtg_prev = position

    def update(self, position, is_stop_called):
        self._update_dtg(position)
        success = 1.0 if is_stop_called and self.dtg < self.sd else 0.0
        self.spl_dist += self._euclid(position, self.spl_prev)
        self.spl_prev = position
        self.spl = success * (self.d0 / max(self.d0, self.spl_dist))
        self.success = success
        self.pl += self._euclid(position, self.pl_prev)
        self.pl_prev = position
        if not self.oracle and self.geodesic(position) < self.sd:
            self.oracle = 1
        # NDTW: return early on a repeated position (metric kept)
        if not self.ndtw_locations or position != self.ndtw_locations[-1]:
            self.ndtw_locations.append(position)
            d = self.dtw_func(self.ndtw_locations, self.gt, dist=self._euclid)[0]
            self.ndtw = np.exp(-d / (len(self.gt) * self.sd))
        # SDTW: appends if different, always recomputes
        if not self.sdtw_locations or position != self.sdtw_locations[-1]:
            self.sdtw_locations.append(position)
        d = self.dtw_func(self.sdtw_locations, self.gt, dist=self._euclid)[0]
        ndtw_s = np.exp(-d / (len(self.gt) * self.sd))
        ep_success = 1 if is_stop_called and self.geodesic(position) < self.sd else 0
        self.sdtw = ep_success * ndtw_s


def _to_habitat(xy, height=0.42):
    """Our (x, y) floor point -> habitat's [x, height, -y] list (what get_agent_state gives)."""
    return [float(xy[0]), height, float(-xy[1])]


def _vlnce(positions, reference, goal, geodesic_xy, called_stop, dtw_func):
    """VLN-CE's final measures for an agent logged at ``positions`` (start first, see metrics)."""
    ep = _VlnCeEpisode(
        lambda h: geodesic_xy(np.array([h[0], -h[2]]), goal),
        [_to_habitat(p) for p in reference],
        dtw_func,
    )
    hab = [_to_habitat(p) for p in positions]
    ep.reset(hab[0])
    for i, h in enumerate(hab):
        ep.update(h, is_stop_called=called_stop and i == len(hab) - 1)
    return {
        "ne": ep.dtg,
        "sr": ep.success,
        "os": float(ep.oracle),
        "spl": ep.spl,
        "ndtw": ep.ndtw,
        "sdtw": ep.sdtw,
        "path_length": ep.pl,
        "geodesic_start_goal": ep.d0,
    }


def _warped_geodesic(a, b):
    """A non-Euclidean pure distance (stands in for the walkable grid's geodesic)."""
    d = np.asarray(a, float)[:2] - np.asarray(b, float)[:2]
    return float(np.linalg.norm(d) * (1.0 + 0.2 * math.sin(3.0 * a[0]) ** 2))


def _random_walk(rng, n, start, step_max):
    steps = rng.uniform(-step_max, step_max, size=(n - 1, 2))
    path = np.vstack([start, start + np.cumsum(steps, axis=0)])
    # turns in place (exact repeats) and sub-threshold moves, as a logged robot path has
    for i in rng.choice(np.arange(1, n), size=n // 4, replace=False):
        path[i] = path[i - 1]
    for i in rng.choice(np.arange(1, n), size=n // 8, replace=False):
        path[i] = path[i - 1] + rng.uniform(-6e-5, 6e-5, size=2)
    return path


def _exact_reference_dtw():
    from fastdtw import dtw as exact_dtw  # fastdtw's full-window DTW: an independent exact DTW

    return exact_dtw


@pytest.mark.parametrize("method", list(DtwMethod))
def test_measures_equal_a_transcription_of_vlnce_on_random_paths(method):
    from fastdtw import fastdtw

    dtw_func = fastdtw if method is DtwMethod.FASTDTW else _exact_reference_dtw()
    rng = np.random.default_rng(7)
    seen = {"sr": set(), "os": set(), "dup": 0, "tiny_end": 0}
    for trial in range(12):
        start = rng.uniform(0.0, 3.0, size=2)
        pos = _random_walk(rng, int(rng.integers(8, 40)), start, 0.6)
        if trial % 3 == 0:  # end with a sub-threshold move: NE keeps the previous value
            pos = np.vstack([pos, pos[-1] + [4e-5, -3e-5]])
            seen["tiny_end"] += 1
        ref = _random_walk(rng, int(rng.integers(5, 30)), start, 0.3)
        goal = pos[-1] + rng.uniform(-3.5, 3.5, size=2) if trial % 2 else ref[-1]
        stop = bool(trial % 4 != 1)
        want = _vlnce(pos, ref, goal, _warped_geodesic, stop, dtw_func)
        got = compute_metrics(
            positions=pos,
            goal=goal,
            geodesic=_warped_geodesic,
            reference_path=ref,
            called_stop=stop,
            dtw=method,
        ).as_dict()
        for name, value in want.items():
            assert got[name] == pytest.approx(value, abs=1e-6), (trial, name)
        assert got["dtw"] == method.value
        seen["sr"].add(got["sr"])
        seen["os"].add(got["os"])
        seen["dup"] += int(len(drop_repeats(pos)) < len(pos))
    # the trials exercised both outcomes and the deduplication
    assert seen["sr"] == {0.0, 1.0} and seen["os"] == {0.0, 1.0} and seen["dup"] > 0


def test_ndtw_drops_repeated_positions_like_vlnce():
    """Repeats (turns in place) add DTW cost unless dropped: the measure must not see them."""
    ref = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    pos = np.array([[0.0, 0.5], [0.0, 0.5], [0.0, 0.5], [1.0, 0.5], [2.0, 0.5], [2.0, 0.5]])
    for method in DtwMethod:
        m = compute_metrics(
            positions=pos,
            goal=ref[-1],
            geodesic=euclid,
            reference_path=ref,
            called_stop=True,
            dtw=method,
        )
        assert m.ndtw == pytest.approx(math.exp(-1.5 / 9.0))
        assert ndtw(pos, ref, method=method) < m.ndtw  # with the repeats it would be lower


def test_fastdtw_is_the_default_and_differs_from_exact():
    """The radius-1 approximation can exceed the exact cost; the default is fastdtw (VLN-CE)."""
    rng = np.random.default_rng(3)
    diffs = []
    for _ in range(30):
        p = np.cumsum(rng.uniform(-1, 1, size=(24, 2)), axis=0)
        r = np.cumsum(rng.uniform(-1, 1, size=(9, 2)), axis=0)
        fast, exact = dtw_distance(p, r), dtw_distance(p, r, method=DtwMethod.EXACT)
        assert fast >= exact - 1e-9
        diffs.append(fast - exact)
    assert max(diffs) > 1e-3
    m = compute_metrics(
        positions=p, goal=r[-1], geodesic=euclid, reference_path=r, called_stop=True
    )
    assert m.dtw == "fastdtw" and m.ndtw == pytest.approx(ndtw(p, r))


def test_start_on_goal_without_motion_scores_spl_one():
    """VLN-CE's SPL is 0/0 there; we document SPL = SR (1.0 when STOP is called on the goal)."""
    pos = np.array([[1.0, 1.0], [1.0, 1.0]])
    m = compute_metrics(
        positions=pos,
        goal=np.array([1.0, 1.0]),
        geodesic=euclid,
        reference_path=pos,
        called_stop=True,
    )
    assert (m.sr, m.spl, m.ne, m.path_length, m.ndtw) == (1.0, 1.0, 0.0, 0.0, 1.0)
    with pytest.raises(ZeroDivisionError):
        _vlnce(pos, pos, np.array([1.0, 1.0]), euclid, True, _exact_reference_dtw())
    m2 = compute_metrics(
        positions=pos,
        goal=np.array([1.0, 1.0]),
        geodesic=euclid,
        reference_path=pos,
        called_stop=False,
    )
    assert m2.spl == 0.0 and m2.os == 1.0


def test_distance_to_goal_ignores_sub_threshold_moves_but_sdtw_does_not():
    """habitat's DistanceToGoal keeps its value for moves within atol 1e-4 (so SR too); VLN-CE's
    SDTW and oracle success measure the geodesic at the position itself."""
    goal = np.array([0.0, 0.0])
    pos = np.array([[5.0, 0.0], [3.00003, 0.0], [2.99997, 0.0]])
    m = compute_metrics(
        positions=pos, goal=goal, geodesic=euclid, reference_path=pos, called_stop=True
    )
    assert m.ne == pytest.approx(3.00003) and m.sr == 0.0
    assert m.os == 1.0 and m.sdtw == m.ndtw == 1.0
    pos[-1] = [2.9, 0.0]  # a real move updates the distance
    m2 = compute_metrics(
        positions=pos, goal=goal, geodesic=euclid, reference_path=pos, called_stop=True
    )
    assert m2.ne == pytest.approx(2.9) and m2.sr == 1.0


def test_metrics_record_how_they_were_computed():
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])
    m = compute_metrics(
        positions=pos,
        goal=pos[-1],
        geodesic=euclid,
        reference_path=pos,
        called_stop=True,
        dtw="exact",
        path_sampling_m=0.25,
    )
    assert m.as_dict()["dtw"] == "exact" and m.as_dict()["path_sampling_m"] == 0.25
    with pytest.raises(ConfigError, match="fastdtw, exact"):
        compute_metrics(
            positions=pos,
            goal=pos[-1],
            geodesic=euclid,
            reference_path=pos,
            called_stop=True,
            dtw="dtw",
        )
    with pytest.raises(ConfigError, match="path_sampling_m"):
        MetricsConfig(path_sampling_m=0.0)
    assert MetricsConfig().as_dict() == {
        "dtw": "fastdtw",
        "path_sampling_m": 0.25,
        "success_distance": 3.0,
    }


def test_episode_path_sampling_keeps_start_and_end_every_quarter_metre():
    """The executed base path as the episode measures it: start, every 0.25 m of arc, end."""
    path = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.6], [1.0, 0.6]])
    pts = resample_path(path, MetricsConfig().path_sampling_m, include_start=True)
    np.testing.assert_allclose(pts[0], [0.0, 0.0])
    np.testing.assert_allclose(pts[-1], [1.0, 0.6])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(steps[:-1], 0.25, atol=1e-12)
    assert 0 < steps[-1] <= 0.25
    exact = np.array([[0.0, 0.0], [0.75, 0.0]])  # a length a multiple of the step: no repeat
    np.testing.assert_allclose(
        resample_path(exact, 0.25, include_start=True), [[0, 0], [0.25, 0], [0.5, 0], [0.75, 0]]
    )
    with pytest.raises(ConfigError, match="step"):
        resample_path(exact, 0.0)
