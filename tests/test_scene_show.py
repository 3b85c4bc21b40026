"""``python -m traj_vln_mj.scene show``: the printed summary, the map and the start views."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from traj_vln_mj.scene.__main__ import main
from traj_vln_mj.viz.topdown import GOAL_RGB, REFERENCE_RGB, START_RGB

os.environ.setdefault("MUJOCO_GL", "egl")


def _read(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


def _has_colour(img: np.ndarray, rgb, tol: int = 12) -> bool:
    return bool((np.abs(img.astype(int) - rgb).max(-1) <= tol).any())


def test_show_episode_prints_and_writes_map_and_views(tmp_path, capsys):
    rc = main(["show", "plain_room", "--episode", "plain_0", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "objects (3):" in out and out.count("  box ") == 3 and "at (4.50, 2.00, 0.35)" in out
    assert "episodes (5):" in out and " *plain_0" in out
    assert "floor area" in out and "free area" in out and "storey 0 of 0..0" in out
    paths = {name: tmp_path / f"plain_room-plain_0-{name}.png" for name in ("map", "neck", "head")}
    for name, p in paths.items():
        assert f"  {name}: {p}" in out and p.is_file()
    m = _read(paths["map"])
    for rgb in (GOAL_RGB, START_RGB, REFERENCE_RGB):
        assert _has_colour(m, rgb), rgb
    for cam in ("neck", "head"):
        view = _read(paths[cam])
        assert view.shape == (480, 640, 3) and view.std() > 10  # a rendered room, not a blank


def test_show_bare_mesh_reports_reachable_area_and_placement(tmp_path, capsys):
    from _scene_scans import slab_with_table_and_box, write_mesh

    glb = write_mesh(tmp_path / "room.glb", slab_with_table_and_box())
    rc = main(["show", str(glb), "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "up axis z (detected, confidence" in out
    line = next(s for s in out.splitlines() if s.startswith("floor area"))
    nums = [float(w) for w in line.replace(",", " ").split() if w.replace(".", "").isdigit()]
    floor, free, reachable = nums[0], nums[1], nums[3]
    assert floor == pytest.approx(36.0, rel=0.05)  # the 6 x 6 m slab
    assert 0 < reachable < free < floor  # the closed box's inside is free but not reachable
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "room-head.png",
        "room-map.png",
        "room-neck.png",
    ]


def test_show_unknown_episode_is_one_line_and_writes_nothing(tmp_path, capsys):
    rc = main(["show", "plain_room", "--episode", "nope", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "unknown episode 'nope'" in err
    assert not (tmp_path / "o").exists()
