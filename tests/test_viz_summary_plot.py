"""summary.png: SR, NE, nDTW and collisions per scene and setting with their bootstrap intervals;
a saturated SR does not hide a difference the other panels show (pixels measured)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.summary import summarise
from traj_vln_mj.eval.sweep import _COLORS, plot_summary

PANEL_W, PANEL_H, LEGEND_H = 560, 340, 40


def _records():
    rng = np.random.default_rng(1)
    out = []
    for scene in ("plain_room", "apartment_1"):
        for w, ne in ((1, 0.3), (8, 1.5)):
            for _ in range(10):
                out.append(
                    {
                        "split": "val",
                        "scene": scene,
                        "waypoints_per_call": w,
                        "status": "ok",
                        "metrics": {
                            "sr": 1.0,
                            "os": 1.0,
                            "spl": 0.9,
                            "ne": ne + rng.normal(0, 0.05),
                            "ndtw": 0.9 - 0.02 * w,
                            "sdtw": 0.8,
                            "collisions": float(w),
                        },
                    }
                )
    return out


def _rows_of(img, panel: int, bgr) -> np.ndarray:
    """Image rows of the pixels of colour ``bgr`` inside panel ``panel`` (0 SR, 1 NE, ...)."""
    ox, oy = (panel % 2) * PANEL_W, LEGEND_H + (panel // 2) * PANEL_H
    region = img[oy : oy + PANEL_H - 60, ox + 70 : ox + PANEL_W - 20].astype(int)
    mask = np.all(np.abs(region - np.asarray(bgr)) < 25, axis=-1)
    return np.nonzero(mask)[0]


def test_summary_plot_separates_settings_when_sr_saturates(tmp_path):
    rows = summarise(_records())
    path = plot_summary(rows, tmp_path / "summary.png")
    img = cv2.imread(str(path))
    assert img.shape == (2 * PANEL_H + LEGEND_H, 2 * PANEL_W, 3)
    w1, w8 = _COLORS[0], _COLORS[1]
    # SR: both settings at 100 %, on the same row
    sr1, sr8 = _rows_of(img, 0, w1), _rows_of(img, 0, w8)
    assert len(sr1) and len(sr8) and abs(np.median(sr1) - np.median(sr8)) <= 1
    # NE: 1.5 m is drawn well above 0.3 m
    ne1, ne8 = _rows_of(img, 1, w1), _rows_of(img, 1, w8)
    assert np.median(ne8) < np.median(ne1) - 100
    # collisions: 8 per episode above 1 per episode
    assert np.median(_rows_of(img, 3, w8)) < np.median(_rows_of(img, 3, w1)) - 100


def test_intervals_are_drawn_as_error_bars(tmp_path):
    """A wider bootstrap interval gives a taller bar (same mean, more spread)."""
    recs = _records()
    for i, r in enumerate(recs):
        if r["waypoints_per_call"] == 8:
            r["metrics"]["ne"] = 1.5 + 0.6 * (-1) ** i
    narrow = cv2.imread(str(plot_summary(summarise(_records()), tmp_path / "a.png")))
    wide = cv2.imread(str(plot_summary(summarise(recs), tmp_path / "b.png")))

    def extent(img):
        rows = _rows_of(img, 1, _COLORS[1])
        return rows.max() - rows.min()

    assert extent(wide) > extent(narrow) + 10


def test_no_rows_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no summary rows"):
        plot_summary([], tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
