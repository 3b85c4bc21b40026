"""VLN-CE metrics against hand-computed values."""

import math

import numpy as np
import pytest

from traj_vln_mj.metrics import compute_metrics, dtw_distance, ndtw, path_length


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
