"""The SDK base: message codecs and pose frames (numerically), its caps, the missing-SDK line,
the headless OpenCV the SDK fork must not replace, and SdkBase driving the twin over real DDS."""

from __future__ import annotations

import importlib.metadata as md
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin, wait_at_rest, wait_until
from traj_vln_mj.control.base import Plant, PlantKind
from traj_vln_mj.control.follower import FollowerConfig, Twist
from traj_vln_mj.control.sdk_base import (
    SDK_INSTALL,
    Odometry,
    SdkBaseConfig,
    SdkError,
    compose_pose2d,
    import_sdk,
    relative_pose2d,
)
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.robot.body_state import BodyState
from traj_vln_mj.robot.constants import G1


def test_compose_and_relative_pose_are_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-3, 3, 3)
        b = rng.uniform(-3, 3, 3)
        np.testing.assert_allclose(relative_pose2d(a, compose_pose2d(a, b)), b, atol=1e-12)
    # a quarter turn: forward in the child frame is +y in the parent frame
    np.testing.assert_allclose(
        compose_pose2d(np.array([1.0, 2.0, math.pi / 2]), np.array([0.5, 0.0, 0.0])),
        [1.0, 2.5, math.pi / 2],
        atol=1e-12,
    )


def test_sport_state_and_lowstate_round_trip():
    require_sdk()
    from traj_vln_mj.control.sdk_base import (
        decode_lowstate,
        decode_sport_state,
        encode_lowstate,
        encode_sport_state,
    )

    odom = Odometry(
        pose2d=np.array([1.5, -2.25, 0.75]),
        velocity=np.array([0.1, 0.2, 0.0]),
        yaw_speed=0.3,
        body_height=0.78,
        rpy=np.array([0.02, -0.03, 0.75]),
        stamp=12.5,
    )
    back = decode_sport_state(encode_sport_state(odom))
    np.testing.assert_allclose(back.pose2d, odom.pose2d, atol=1e-6)
    np.testing.assert_allclose(back.velocity, odom.velocity, atol=1e-6)
    np.testing.assert_allclose(back.rpy, odom.rpy, atol=1e-6)
    assert back.stamp == pytest.approx(12.5)
    assert back.body_height == pytest.approx(0.78, abs=1e-6)
    joints = {name: 0.01 * i for i, name in enumerate(G1.JOINT_NAMES)}
    body = BodyState(joint_positions=joints, pelvis_roll=0.05, pelvis_pitch=-0.04)
    msg = encode_lowstate(body, yaw=0.75)
    assert msg.motor_state[3].q == pytest.approx(0.03)  # left knee is motor 3 on the G1
    got = decode_lowstate(msg, pelvis_height=0.77)
    for name, q in joints.items():
        assert got.joint_positions[name] == pytest.approx(q, abs=1e-6)
    assert (got.pelvis_roll, got.pelvis_pitch, got.pelvis_height) == pytest.approx(
        (0.05, -0.04, 0.77), abs=1e-6
    )


def test_caps_clip_every_component_and_must_stay_below_the_follower():
    cfg = SdkBaseConfig(max_vx=0.3, max_vy=0.1, max_wz=0.5)
    assert cfg.cap(Twist(0.9, -0.4, -2.0)) == Twist(0.3, -0.1, -0.5)
    assert cfg.cap(Twist(float("nan"), 0.05, 0.2)) == Twist(0.0, 0.05, 0.2)
    cfg.check_caps(FollowerConfig())
    with pytest.raises(ConfigError, match="max_vx 0.9 exceeds the follower"):
        SdkBaseConfig(max_vx=0.9).check_caps(FollowerConfig())
    with pytest.raises(ConfigError, match="must exceed the control period"):
        SdkBaseConfig(command_duration=0.1).check_caps(FollowerConfig(rate_hz=10.0))
    with pytest.raises(ConfigError):
        SdkBaseConfig(max_vx=0.0)


def test_missing_sdk_is_one_line_naming_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "unitree_sdk2py", None)
    with pytest.raises(SdkError) as err:
        import_sdk()
    assert SDK_INSTALL in str(err.value) and "\n" not in str(err.value)


def test_opencv_is_still_the_headless_build():
    # the SDK fork declares opencv-python (GUI, needs libGL); it is installed with --no-deps
    import cv2

    assert "opencv-python" not in {d.metadata["Name"] for d in md.distributions()}
    headless = md.files("opencv-python-headless")
    cv2_init = next(f for f in headless if str(f).endswith("cv2/__init__.py"))
    assert Path(cv2.__file__).resolve() == Path(cv2_init.locate()).resolve()
    gui = next(line for line in cv2.getBuildInformation().splitlines() if "GUI:" in line)
    assert gui.split(":", 1)[1].strip() == "NONE"


# -- over DDS --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base_and_twin(tmp_path_factory):
    require_sdk()
    from traj_vln_mj.control.sdk_base import SdkBase

    twin = start_twin(
        tmp_path_factory.mktemp("sdk_twin"),
        "plain_room",
        "--start",
        "2",
        "2",
        "0",
        "--fsm",
        "500",
    )
    try:
        base = SdkBase(SdkBaseConfig(interface=IFACE, domain=DOMAIN, max_vx=0.4))
        yield base, twin
    finally:
        twin.stop()


def test_sdk_base_is_a_plant_whose_odometry_follows_its_commands(base_and_twin):
    base, twin = base_and_twin
    assert isinstance(base, Plant) and base.kind is PlantKind.SDK
    assert base.require_walking() == 500
    start = np.array([10.0, 20.0, math.pi / 2])  # the episode frame: a quarter turn from odom
    base.reset(start)
    np.testing.assert_allclose(base.odometry(), start, atol=1e-6)
    n0 = len(twin.commands("SetVelocity"))
    for _ in range(10):
        base.apply(Twist(0.6, 0.0, 0.0), 0.1)  # capped to 0.4 m/s
    base.stop()
    moved = base.odometry()
    sent = twin.commands("SetVelocity")[n0:]
    assert [s["params"]["velocity"] for s in sent] == [[0.4, 0.0, 0.0]] * 10 + [[0.0, 0.0, 0.0]]
    assert all(s["params"]["duration"] == 0.25 for s in sent[:10])
    # forward in the episode frame is +y; 0.4 m/s from the first command to StopMove
    logged = sent[-1]["time"] - sent[0]["time"]
    assert moved[1] - start[1] == pytest.approx(0.4 * logged, abs=0.03)
    assert abs(moved[0] - start[0]) < 0.01


def test_sdk_base_dead_client_stops_within_the_command_duration(base_and_twin):
    base, twin = base_and_twin
    base.reset(np.zeros(3))
    base.send(Twist(0.3, 0.0, 0.0))  # and then nothing more: the client "died"
    assert wait_until(lambda: base.odometry()[0] > 0.01, 10.0)  # it walks
    assert wait_at_rest(base.odometry, 10.0)  # and stops once the command lapsed
    p1 = base.odometry()
    time.sleep(0.3)
    np.testing.assert_allclose(base.odometry(), p1, atol=1e-9)
    assert p1[0] == pytest.approx(0.3 * 0.25, abs=0.01)


def test_sdk_base_body_state_gives_the_twins_true_base_T_cam_through_pinocchio(base_and_twin):
    base, twin = base_and_twin
    from traj_vln_mj.robot import PinocchioCameras
    from traj_vln_mj.twin_frames import TwinFrames

    assert wait_until(lambda: base.body_state().joint_positions, 5.0)
    frame_source = TwinFrames(twin.frames_url)
    z = frame_source.frame("head", depth=True)
    body = base.body_state()
    believed = PinocchioCameras().base_T_cam("head", body)
    import io
    import urllib.request

    with urllib.request.urlopen(f"{twin.frames_url}/frame?camera=head&depth=0") as resp:
        true_base_T_cam = np.load(io.BytesIO(resp.read()))["base_T_cam"]
    np.testing.assert_allclose(believed[:3, 3], true_base_T_cam[:3, 3], atol=0.01)
    np.testing.assert_allclose(believed[:3, :3], true_base_T_cam[:3, :3], atol=0.01)
    assert z.rgb.shape == (480, 640, 3) and np.isfinite(z.depth).mean() > 0.5
    assert frame_source.intrinsics("head").fx == pytest.approx(613.8)


def test_sdk_base_refuses_outside_walking_naming_the_state(base_and_twin):
    base, twin = base_and_twin
    assert base._client.SetFsmId(3) == 0
    try:
        with pytest.raises(SdkError, match="FSM state 3, not a walking state"):
            base.require_walking()
        with pytest.raises(SdkError, match="refused with code 7301"):
            base.send(Twist(0.1, 0.0, 0.0))
    finally:
        assert base._client.SetFsmId(706) == 0 and base._client.SetFsmId(500) == 0


def test_sdk_base_halt_stops_and_sends_no_more_twists(base_and_twin):
    base, twin = base_and_twin
    base.reset(np.zeros(3))
    n0 = len(twin.commands("SetVelocity"))
    assert base.halt("test") == 0
    step = base.apply(Twist(0.3, 0.0, 0.0), 0.1)
    assert step.collided and base.halted == "test"
    got = twin.commands("SetVelocity")[n0:]
    assert [(c["params"]["velocity"], c["params"]["duration"]) for c in got] == [
        ([0.0, 0.0, 0.0], 1.0)
    ]
    base.reset(np.zeros(3))  # a new episode clears the halt
    assert base.halted is None


@pytest.mark.parametrize(
    "module, argv",
    [
        ("traj_vln_mj.twin", ["plain_room", "--domain", "1", "--out", "unused_twin"]),
        (
            "traj_vln_mj.deploy",
            ["go", "--planner", "teacher", "--mounts", "m.toml", "--iface", "lo", "--out", "x"],
        ),
    ],
)
def test_twin_and_deploy_without_the_sdk_say_how_to_install_it(module, argv, tmp_path):
    import subprocess

    code = (
        "import sys; sys.modules['unitree_sdk2py'] = None; import importlib; "
        f"sys.exit(importlib.import_module({module!r}).main({argv!r}))"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and SDK_INSTALL in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing written
