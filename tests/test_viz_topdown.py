"""The top-down map: legend panel, a scale bar of the right length, object footprints and
labels, the goal's success circle at the right radius (synthetic grid, pixels measured)."""

from __future__ import annotations

import numpy as np
import pytest

from traj_vln_mj.scene.objects import SemanticObject
from traj_vln_mj.scene.walkable import WalkableGrid
from traj_vln_mj.viz.topdown import (
    GOAL_RGB,
    LEGEND_WIDTH,
    OBJECT_RGB,
    draw_topdown,
    nice_length,
)

RES, SCALE = 0.05, 4  # 80 pixels per metre


@pytest.fixture
def grid():
    free = np.ones((120, 160), bool)  # 8 m x 6 m
    free[:, :4] = False
    return WalkableGrid(resolution=RES, origin=np.zeros(2), free=free, floor=free | True)


def _is(img, rgb, tol=30):
    return np.all(np.abs(img.astype(int) - np.asarray(rgb)) <= tol, axis=-1)


def test_nice_length_picks_round_lengths():
    assert nice_length(0.3) == 0.5
    assert nice_length(1.9) == 1.0
    assert nice_length(2.0) == 2.0
    assert nice_length(7.0) == 5.0
    assert nice_length(23.0) == 20.0


def test_map_has_a_legend_panel_and_a_scale_bar_of_the_right_length(grid):
    img = draw_topdown(grid, scale=SCALE)
    h, w = grid.shape[0] * SCALE, grid.shape[1] * SCALE
    assert img.shape[1] == w + LEGEND_WIDTH and img.shape[0] >= h
    assert np.all(img[:h, w + 1 :][:10] == 255)  # the panel is white paper
    # the bar: its end ticks (dark columns just above the bar's row) are one round length apart
    bottom = img[h - 40 : h, :w]
    black = np.all(bottom < 30, axis=-1)
    bar_row = int(np.argmax(black.sum(1)))
    ticks = np.flatnonzero(black[bar_row - 4])
    want = nice_length(0.25 * w / (SCALE / RES)) * SCALE / RES  # 2 m = 160 px
    assert ticks.max() - ticks.min() == pytest.approx(want, abs=3)
    assert black[bar_row].sum() == pytest.approx(want, abs=6)


def test_objects_are_outlined_and_labelled_and_the_goal_circle_has_its_radius(grid):
    box = SemanticObject(label="sofa", position=[4.0, 3.0, 0.4], extent=[2.0, 1.0, 0.8])
    plain = draw_topdown(grid, scale=SCALE)
    img = draw_topdown(grid, objects=[box], goal=[2.0, 2.0], success_radius=1.0, scale=SCALE)
    # footprint outline: 2 m x 1 m = 160 x 80 px around the centre (column 320, row 240)
    cu, cv = 4.0 / RES * SCALE + SCALE / 2, (grid.shape[0] - 1 - 3.0 / RES) * SCALE + SCALE / 2
    outline = _is(img, OBJECT_RGB)
    cols = np.flatnonzero(outline[int(cv)])
    assert cols.min() == pytest.approx(cu - 80, abs=3) and cols.max() == pytest.approx(
        cu + 80, abs=3
    )
    rows = np.flatnonzero(outline[:, int(cu) - 60])
    assert rows.min() == pytest.approx(cv - 40, abs=3) and rows.max() == pytest.approx(
        cv + 40, abs=3
    )
    # the label: dark text on a white patch at the centre, absent without the object
    patch = img[int(cv) - 8 : int(cv) + 8, int(cu) - 20 : int(cu) + 20]
    assert (patch.max(-1) < 80).sum() > 20 and (patch.min(-1) > 240).sum() > 100
    assert (plain[int(cv) - 8 : int(cv) + 8, int(cu) - 20 : int(cu) + 20].max(-1) < 80).sum() == 0
    # success circle of 1 m = 80 px around the goal
    gu, gv = 2.0 / RES * SCALE + SCALE / 2, (grid.shape[0] - 1 - 2.0 / RES) * SCALE + SCALE / 2
    ring = _is(img[:, : grid.shape[1] * SCALE], GOAL_RGB)
    vv, uu = np.nonzero(ring)
    r = np.hypot(uu - gu, vv - gv)
    assert np.median(r[r > 20]) == pytest.approx(80, abs=3)
