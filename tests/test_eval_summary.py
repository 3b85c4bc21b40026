"""Summary rows and intervals, the table, the JSON, and the sweep plot, on synthetic records."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.summary import (
    format_table,
    mean_interval,
    summarise,
    summary_json,
    write_summary,
)
from traj_vln_mj.eval.sweep import plot_sweep, sweep_points


def _rec(split, scene, ep, wpc, sr, status="ok"):
    metrics = None
    if status == "ok":
        metrics = {
            "ne": 1.0 + ep,
            "os": 1.0,
            "sr": sr,
            "spl": 0.5 * sr,
            "ndtw": 0.6,
            "sdtw": 0.6 * sr,
            "collisions": ep,
        }
    return {
        "key": f"{scene}/{ep}/w{wpc}",
        "split": split,
        "scene": scene,
        "episode_id": str(ep),
        "waypoints_per_call": wpc,
        "status": status,
        "metrics": metrics,
    }


def test_mean_interval():
    iv = mean_interval([0.0, 1.0] * 50)
    assert iv.mean == pytest.approx(0.5)
    assert 0.35 < iv.lo < 0.5 < iv.hi < 0.65
    assert mean_interval([0.0, 1.0] * 50) == iv  # reproducible
    assert mean_interval([2.0]).mean == 2.0 and mean_interval([2.0]).lo is None
    assert mean_interval([]).mean is None
    constant = mean_interval([1.0] * 5)
    assert (constant.lo, constant.hi) == (1.0, 1.0)


def test_rows_per_split_scene_and_pooled():
    recs = [_rec("val", "a", i, 1, float(i % 2)) for i in range(4)]
    recs += [_rec("val", "b", i, 1, 1.0) for i in range(2)]
    recs += [_rec("val", "b", 9, 1, 0.0, status="crashed")]
    recs += [_rec("test", "a", i, 1, 0.0) for i in range(3)]
    rows = summarise(recs)
    keys = [(r.split, r.scene) for r in rows]
    assert keys == [("test", "a"), ("val", "a"), ("val", "b"), ("val", "all"), ("all", "all")]
    by = {(r.split, r.scene): r for r in rows}
    assert (by["val", "b"].n, by["val", "b"].failed) == (2, 1)
    assert by["val", "all"].n == 6 and by["val", "all"].metrics["sr"].mean == pytest.approx(4 / 6)
    assert by["all", "all"].n == 9
    assert by["test", "a"].metrics["collisions"].mean == pytest.approx(1.0)
    table = format_table(rows)
    for word in ("split", "NE", "OS", "SR", "SPL", "nDTW", "SDTW", "Coll", "1!", "left out"):
        assert word in table
    js = summary_json(rows)
    assert js["groups"][1]["metrics"]["sr"] == {
        "mean": 0.5,
        "lo": pytest.approx(0.0, abs=0.5),
        "hi": pytest.approx(1.0, abs=0.5),
    }


def test_single_scene_split_has_no_pooled_row(tmp_path):
    rows = summarise([_rec("val", "a", i, w, 1.0) for i in range(3) for w in (1, 2)])
    assert [(r.scene, r.waypoints_per_call) for r in rows] == [("a", 1), ("a", 2)]
    path = write_summary(rows, tmp_path / "summary.json")
    assert path.read_text().startswith("{")


def test_sweep_plot(tmp_path):
    recs = [
        _rec(split, "a", i, w, float(i < 6 - w))
        for split in ("r2r", "rxr")
        for i in range(6)
        for w in (1, 2, 4, 8)
    ]
    points = sweep_points(summarise(recs))
    assert [(p.split, p.waypoints_per_call) for p in points] == [
        (s, w) for s in ("r2r", "rxr") for w in (1, 2, 4, 8)
    ]
    assert points[0].sr.mean == pytest.approx(5 / 6)
    png = plot_sweep(points, tmp_path / "sweep.png", size=(640, 400))
    img = cv2.imread(str(png))
    assert img.shape == (400, 640, 3)
    assert (img < 250).any(axis=2).mean() > 0.01  # something was drawn
    assert not np.all(img == img[0, 0])
    with pytest.raises(ConfigError, match="no sweep points"):
        plot_sweep([], tmp_path / "empty.png")


def test_summary_says_how_the_measures_were_computed():
    recs = [_rec("val", "a", i, 1, 1.0) for i in range(3)]
    for r in recs:
        r["metrics"].update(dtw="fastdtw", path_sampling_m=0.25)
    rows = summarise(recs)
    assert rows[0].measures == {"dtw": ["fastdtw"], "path_sampling_m": [0.25]}
    assert "DTW fastdtw, path sampled every 0.25 m" in format_table(rows)
    js = summary_json(rows)
    assert js["groups"][0]["measures"] == {"dtw": ["fastdtw"], "path_sampling_m": [0.25]}
    assert js["measures"] == "VLN-CE measures, DTW fastdtw, path sampled every 0.25 m"
    # results from before the fields existed, mixed with dedup-only ones, are not hidden
    old = [_rec("val", "b", 0, 1, 1.0)]
    raw = _rec("val", "b", 1, 1, 1.0)
    raw["metrics"].update(dtw="exact", path_sampling_m=None)
    note = format_table(summarise(recs + old + [raw]))
    assert "DTW exact, fastdtw, unrecorded" in note
    assert "every 0.25 m, every control period, unrecorded" in note
