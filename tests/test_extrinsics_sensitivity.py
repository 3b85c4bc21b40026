"""sensitivity: waypoint errors follow the geometry; tables, plot and episodes are produced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.extrinsics.__main__ import main, parse_amounts
from traj_vln_mj.extrinsics.sensitivity import (
    markdown_tables,
    plot_png,
    sensitivity_table,
    waypoint_csv,
    waypoint_errors,
)
from traj_vln_mj.geometry import invert_transform
from traj_vln_mj.robot import PinocchioCameras, load_mounts


@pytest.fixture(scope="module")
def head():
    mounts = load_mounts()
    base_T_cam = PinocchioCameras(mounts=mounts).base_T_cam("head")
    return mounts["head"], base_T_cam @ invert_transform(mounts["head"].parent_T_cam), base_T_cam


def test_translation_errors_move_waypoints_by_the_same_amount(head):
    mount, base_T_parent, _ = head
    for row in waypoint_errors(mount, base_T_parent, "x", 0.03):
        assert row.error_xy_m == pytest.approx(0.03, abs=1e-9)
    for row in waypoint_errors(mount, base_T_parent, "z", 0.03):  # true depth: only lifts
        assert row.error_xy_m == pytest.approx(0.0, abs=1e-9)
        assert row.error_3d_m == pytest.approx(0.03, abs=1e-9)


def test_pitch_error_with_depth_is_height_times_angle(head):
    mount, base_T_parent, base_T_cam = head
    h, cx = base_T_cam[2, 3], base_T_cam[0, 3]
    d = math.radians(2.0)
    rows = waypoint_errors(mount, base_T_parent, "pitch", 2.0, (1.0, 2.0, 3.0))
    for row in rows:  # a rotation about the camera centre: horizontal part ~ angle * height
        exact = abs((row.range_m - cx) * (math.cos(d) - 1) - h * math.sin(d))
        assert row.error_xy_m == pytest.approx(exact, rel=1e-3)
    assert [r.in_view for r in rows] == [True, True, False]
    yaw = waypoint_errors(mount, base_T_parent, "yaw", 1.0, (1.0, 2.0))
    assert yaw[1].error_xy_m > 1.8 * yaw[0].error_xy_m


def test_tables_and_plot(head):
    mount, base_T_parent, _ = head
    rows = sensitivity_table(mount, base_T_parent, parse_amounts(["pitch=2"], []))
    assert len(rows) == 30
    md = markdown_tables(rows, None)
    assert "| pitch | +2 deg |" in md
    assert waypoint_csv(rows).count("\n") == 31
    img = plot_png(rows)
    assert img.shape == (480, 900, 3) and img.dtype == np.uint8 and img.min() < 100


def test_cli_with_one_episode(tmp_path):
    out = tmp_path / "sens"
    rc = main(
        [
            "sensitivity",
            "--out",
            str(out),
            "--only",
            "pitch",
            "yaw",
            "--episodes",
            "1",
            "--max-calls",
            "12",
        ]
    )
    assert rc == 0
    assert {p.name for p in out.iterdir()} == {
        "sensitivity.md",
        "sensitivity.csv",
        "sensitivity.png",
        "sensitivity.json",
    }
    md = (out / "sensitivity.md").read_text()
    assert "none (baseline)" in md and "pitch +3 deg" in md


def test_bad_amounts():
    from traj_vln_mj.errors import ConfigError

    with pytest.raises(ConfigError, match="NAME=VALUE"):
        parse_amounts(["tilt=2"], [])
    assert main(["sensitivity", "--amounts", "pitch=abc"]) == 2
