"""``--controller module:Class`` and ``--controller-config`` through ``run`` (in process) and the
resolved controller recorded in the run folder; ``deploy`` against the twin is in
tests/test_deploy.py (``test_deploy_runs_a_controller_named_module_class``)."""

from __future__ import annotations

import json

import numpy as np

from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.run import main


def _run(tmp_path, *extra: str) -> tuple[int, dict | None]:
    out = tmp_path / "run"
    argv = ["plain_room", "--episode", "plain_0", "--planner", "teacher", "--no-video"]
    rc = main([*argv, "--out", str(out), "--max-calls", "3", *extra])
    path = out / "episode.json"
    return rc, json.loads(path.read_text()) if path.is_file() else None


def test_a_controller_from_a_test_module_drives_run_and_is_recorded(tmp_path):
    cfg = tmp_path / "creep.toml"
    cfg.write_text("vx = 0.35\nsteps = 3\n")
    rc, episode = _run(
        tmp_path,
        "--controller",
        "tests.controllers_support:CreepController",
        "--controller-config",
        str(cfg),
    )
    assert episode is not None and rc in (0, 1, 3, 4, 5, 6, 7, 8)
    recorded = episode["config"]["controller"]
    assert recorded["class"] == "tests.controllers_support:CreepController"
    assert recorded["settings"] == {"dt": 0.1, "vx": 0.35, "steps": 3}
    assert recorded["config_sha256"]
    # every moving twist the loop sent is the test controller's own (the loop adds zero twists
    # while it settles)
    twists = np.asarray([v[1:] for v in episode["twists"]["values"]])
    moving = twists[np.any(np.abs(twists) > 0, axis=1)]
    assert len(moving) > 0
    np.testing.assert_allclose(moving, [[0.35, 0.0, 0.0]] * len(moving))


def test_the_shipped_follower_is_recorded_with_the_loops_settings(tmp_path):
    rc, episode = _run(tmp_path)
    assert episode is not None
    recorded = episode["config"]["controller"]
    assert recorded["name"] == "follower"
    assert recorded["class"].endswith("follower_controller:FollowerController")
    assert recorded["settings"]["max_vx"] == 0.5 and recorded["config_file"] is None


def test_an_unknown_controller_setting_is_one_line_bad_input(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("vx = 0.3\nspeed = 2\n")
    rc, episode = _run(
        tmp_path,
        "--controller",
        "tests.controllers_support:CreepController",
        "--controller-config",
        str(cfg),
    )
    err = capsys.readouterr().err
    assert rc == BAD_INPUT_EXIT and episode is None
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and "speed" in lines[0] and "vx" in lines[0], err
    assert not (tmp_path / "run").exists()


def test_an_unknown_controller_name_lists_the_shipped_ones(tmp_path, capsys):
    rc, _ = _run(tmp_path, "--controller", "wobble")
    err = capsys.readouterr().err
    assert rc == BAD_INPUT_EXIT
    assert "follower" in err and "pure-pursuit" in err and "mpc" in err, err
