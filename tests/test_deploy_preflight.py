"""deploy's checks before anything moves (pure, and the command line without a robot): watchdog
bounds, mount plausibility, serials, one robot per domain, the frames' identity, and every
configuration error as one line, exit 2, before any RPC."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

from tests.twin_support import DOMAIN, IFACE, require_sdk
from traj_vln_mj.geometry import Intrinsics
from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.preflight import (
    ImplausibleMountError,
    PreflightError,
    check_frames_identity,
    check_mounts,
    check_one_robot,
    check_serials,
    check_watchdog_bounds,
    mount_problems,
)
from traj_vln_mj.robot import load_mounts

MOUNTS = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"
D435 = Intrinsics(fx=613.8, fy=613.9, cx=317.1, cy=248.8, width=640, height=480)


class _Writer(NamedTuple):
    writer: str
    participant: str


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = MOUNTS.read_text()
    assert old in text
    path = tmp_path / "mounts.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_watchdog_settings_have_upper_bounds():
    check_watchdog_bounds(command_duration=1.0, odom_timeout=2.0, planner_timeout=120.0)
    for name, value in (
        ("command_duration", 864000.0),
        ("odom_timeout", 30.0),
        ("planner_timeout", 1e9),
        ("odom_timeout", math.nan),
        ("planner_timeout", 0.0),
    ):
        with pytest.raises(PreflightError, match=f"--{name.replace('_', '-')} must be in"):
            check_watchdog_bounds(**{name: value})


def test_the_shipped_mounts_are_plausible_for_the_d435():
    mounts = load_mounts(MOUNTS)
    heights = {"head": 1.26, "neck": 1.15}
    assert mount_problems(mounts, {"head": D435}, heights) == []


def test_implausible_mounts_are_named_and_refused_unless_accepted(tmp_path):
    mounts = load_mounts(MOUNTS)
    head = mounts["head"]
    small = dataclasses.replace(head, intrinsics=dataclasses.replace(D435, fx=61.38))
    problems = mount_problems({"head": small}, {"head": D435}, {"head": 1.26})
    assert (
        len(problems) == 1
        and "intrinsics.fx = 61.38 is 90 % off the device's own 613.8" in (problems[0])
    )
    # 4.5 % off is inside the 5 % tolerance
    near = dataclasses.replace(head, intrinsics=dataclasses.replace(D435, fx=613.8 * 1.045))
    assert mount_problems({"head": near}, {"head": D435}, {}) == []
    assert "4.30 m above the floor" in mount_problems({"head": head}, {}, {"head": 4.3})[0]
    assert mount_problems({"head": head}, {}, {"head": 0.29})
    degrees = load_mounts(_edited(tmp_path, "rpy = [0.0, 0.8307767239493009, 0.0]",
                                  "rpy = [0, 47.6, 0]"))  # fmt: skip
    (problem,) = mount_problems(degrees, {}, {})
    assert "cameras.head.rpy = [0.0, 47.6, 0.0]: an angle over pi" in problem
    assert "0.8308" in problem  # what it would be in radians
    with pytest.raises(ImplausibleMountError, match="give --accept-mounts"):
        check_mounts([problem], accept=False)
    assert check_mounts([problem], accept=True) == [problem]


def test_a_realsense_serial_must_be_the_calibrated_devices(tmp_path):
    mounts = load_mounts(_edited(tmp_path, "[cameras.head]\n", '[cameras.head]\nserial = "111"\n'))
    assert mounts["head"].serial == "111"
    check_serials(mounts, {"head": "111"}, "m.toml")
    with pytest.raises(PreflightError, match="device 222 but m.toml was calibrated on device 111"):
        check_serials(mounts, {"head": "222"}, "m.toml")
    with pytest.raises(PreflightError, match="cameras.neck names no serial"):
        check_serials(mounts, {"neck": "333"}, "m.toml")


def test_one_robot_per_domain_and_frames_from_the_commanded_twin():
    one = [_Writer("w1", "p1")]
    assert check_one_robot(one, "rt/odommodestate", 7) == one
    with pytest.raises(PreflightError, match="2 writers publish rt/odommodestate on DDS domain 7"):
        check_one_robot([*one, _Writer("w2", "p2")], "rt/odommodestate", 7)
    with pytest.raises(PreflightError, match="no robot publishes"):
        check_one_robot([], "rt/odommodestate", 7)
    ident = {"domain": 7, "participant": "p1", "instance": "abc"}
    check_frames_identity(ident, domain=7, writers=one)
    with pytest.raises(PreflightError, match="twin on DDS domain 7, but deploy commands domain 8"):
        check_frames_identity(ident, domain=8, writers=one)
    with pytest.raises(PreflightError, match="not from the robot deploy commands"):
        check_frames_identity(ident, domain=7, writers=[_Writer("w9", "p9")])


def _deploy(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "traj_vln_mj.deploy", "go", "--planner", "http://127.0.0.1:9",
           "--iface", IFACE, "--domain", str(DOMAIN), "--out", str(tmp_path / "run"),
           *args]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180)


@pytest.mark.parametrize(
    "args, message",
    [
        ((), "error: --camera is required: realsense (the robot's cameras) or twin"),
        (("--camera", "twin", "--command-duration", "864000"), "--command-duration must be in"),
        (("--camera", "twin", "--odom-timeout", "30"), "--odom-timeout must be in (0, 2] s"),
        (("--camera", "twin", "--planner-timeout", "1e9"), "--planner-timeout must be in"),
    ],
)
def test_deploy_refuses_bad_flags_in_one_line_before_anything(tmp_path, args, message):
    require_sdk()
    res = _deploy(tmp_path, "--mounts", str(MOUNTS), *args)
    assert res.returncode == BAD_INPUT_EXIT, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and message in res.stderr
    assert not (tmp_path / "run").exists()


def test_deploy_refuses_a_misspelled_parent_body_before_any_rpc(tmp_path):
    require_sdk()
    bad = _edited(tmp_path, 'parent = "torso_link"', 'parent = "torso_lnk"')
    missing = tmp_path / "one.toml"
    missing.write_text(MOUNTS.read_text().split("[cameras.neck]")[0])
    # no twin runs on the domain: a check reached after the first RPC would fail differently
    res = _deploy(tmp_path, "--mounts", str(bad), "--camera", "twin")
    assert res.returncode == BAD_INPUT_EXIT, res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert "torso_lnk" in line and "StopMove" not in line
    res = _deploy(tmp_path, "--mounts", str(missing), "--camera", "twin")
    (line,) = res.stderr.strip().splitlines()
    assert f"{missing}: no [cameras.neck] table" in line


def test_a_watchdog_that_never_started_closes_quietly():
    # a failure before the loop starts must not turn into "cannot join thread before it is started"
    from traj_vln_mj.deploy import Watchdog, WatchedPlanner

    class _Idle:
        name = "idle"

    Watchdog(None, WatchedPlanner(_Idle()), planner_timeout=1.0, odom_timeout=1.0).close()
