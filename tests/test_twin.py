"""The DDS twin: the command timeline's maths, and the SDK's own LocoClient driving the twin over
real DDS on loopback (no project code on the client side of those tests)."""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest

from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin, wait_until
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.twin import (
    CODE_NOT_WALKING,
    CommandTimeline,
    VelocityCommand,
    parse_velocity,
)

# -- the command timeline (pure) -------------------------------------------------------------------


def _integrate(segments) -> float:
    return sum(s.twist.vx * s.dt for s in segments)


def test_timeline_command_takes_effect_at_receipt_and_lapses_after_its_duration():
    tl = CommandTimeline(0.0)
    tl.submit(VelocityCommand(Twist(0.3), received=0.25, duration=1.0))
    segs = tl.advance(0.5) + tl.advance(3.0)
    # 0.3 m/s from 0.25 s to 1.25 s, nothing before or after
    assert _integrate(segs) == pytest.approx(0.3, abs=1e-12)
    assert sum(s.dt for s in segs) == pytest.approx(3.0)
    assert tl.twist_at_now() == Twist()


def test_timeline_new_command_replaces_the_previous_one():
    tl = CommandTimeline(0.0)
    tl.submit(VelocityCommand(Twist(0.3), received=0.0, duration=864000.0))
    tl.submit(VelocityCommand(Twist(0.1), received=1.0, duration=0.5))
    tl.submit(VelocityCommand(Twist(0.0), received=2.0, duration=1.0))
    segs = tl.advance(5.0)
    # 1 s at 0.3, 0.5 s at 0.1, then the replaced continuous command does NOT come back
    assert _integrate(segs) == pytest.approx(0.35, abs=1e-12)


def test_timeline_keeps_commands_received_after_the_integrated_time():
    tl = CommandTimeline(0.0)
    tl.submit(VelocityCommand(Twist(0.2), received=2.0, duration=1.0))
    assert _integrate(tl.advance(1.0)) == 0.0
    assert _integrate(tl.advance(2.5)) == pytest.approx(0.1)
    assert tl.twist_at_now() == Twist(0.2)


def test_parse_velocity_accepts_the_sdk_json_and_rejects_malformed():
    assert parse_velocity('{"velocity": [0.3, 0, 0.1], "duration": 1}') == (
        Twist(0.3, 0.0, 0.1),
        1.0,
    )
    for bad in (
        '{"velocity": [1, 2]}',
        '{"duration": 1}',
        "nope",
        '{"velocity": [1, 0, 0], "duration": -1}',
        '{"velocity": [NaN, 0, 0], "duration": 1}',
    ):
        with pytest.raises((ValueError, KeyError)):
            parse_velocity(bad)


# -- the twin over DDS -----------------------------------------------------------------------------


class _Latest:
    """Latest sample of a topic and how many arrived (SDK subscriber, no project code)."""

    def __init__(self, topic: str, msg_type) -> None:
        from unitree_sdk2py.core.channel import ChannelSubscriber

        self.msg = None
        self.count = 0
        self._lock = threading.Lock()
        self._sub = ChannelSubscriber(topic, msg_type)
        self._sub.Init(self._on, 1)

    def _on(self, msg) -> None:
        with self._lock:
            self.msg, self.count = msg, self.count + 1

    def position(self) -> np.ndarray:
        with self._lock:
            return np.array(self.msg.position[:2], dtype=float)


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    require_sdk()
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
    from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
    from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_

    proc = start_twin(tmp_path_factory.mktemp("twin"), "plain_room", "--start", "2", "2", "0")
    try:
        ChannelFactoryInitialize(DOMAIN, IFACE)
        client = LocoClient()
        client.SetTimeout(3.0)
        client.Init()
        assert client.SetFsmId(706) == 0  # damp -> stand up (walking needs a standing robot)
        odom = _Latest("rt/odommodestate", SportModeState_)
        low = _Latest("rt/lowstate", LowState_)
        assert wait_until(lambda: odom.msg is not None and low.msg is not None, 10.0)
        yield proc, client, odom, low
        for sub in (odom, low):  # their callbacks would load the GIL of later test modules
            sub._sub.Close()
    finally:
        proc.stop()


def _settled_position(odom: _Latest) -> np.ndarray:
    """Position once two samples 0.1 s apart agree (the robot stopped)."""
    time.sleep(0.1)
    return odom.position()


def test_loco_client_continuous_move_then_stop_moves_velocity_times_logged_duration(twin):
    proc, client, odom, _ = twin
    assert client.SetFsmId(500) == 0
    p0 = _settled_position(odom)
    n0 = len(proc.commands("SetVelocity"))
    client.Move(0.3, 0.0, 0.0, True)
    time.sleep(3.0)
    client.StopMove()
    time.sleep(0.3)
    p1 = odom.position()
    time.sleep(0.3)
    p2 = odom.position()
    moves = proc.commands("SetVelocity")[n0:]
    assert [m["params"]["velocity"] for m in moves] == [[0.3, 0, 0], [0.0, 0.0, 0.0]]
    assert moves[0]["params"]["duration"] == 864000.0
    logged = moves[1]["time"] - moves[0]["time"]
    assert 2.9 < logged < 3.6
    # yaw 0: forward is +x
    assert p1[0] - p0[0] == pytest.approx(0.3 * logged, abs=0.05)
    assert abs(p1[1] - p0[1]) < 0.01
    np.testing.assert_allclose(p2, p1, atol=1e-6)  # StopMove stopped it


def test_loco_client_move_without_continuous_flag_lapses_after_one_second(twin):
    proc, client, odom, _ = twin
    assert client.SetFsmId(500) == 0
    p0 = _settled_position(odom)
    client.Move(0.3, 0.0, 0.0)  # the SDK sends duration 1
    time.sleep(1.8)
    p1 = odom.position()
    assert p1[0] - p0[0] == pytest.approx(0.3, abs=0.02)
    assert abs(float(odom.msg.velocity[0])) < 1e-6
    assert proc.commands("SetVelocity")[-1]["params"]["duration"] == 1


def test_loco_client_get_fsm_and_api_version(twin):
    _, client, _, _ = twin
    assert client.SetFsmId(501) == 0
    code, data = client._Call(7001, "{}")
    assert code == 0 and json.loads(data) == {"data": 501}
    assert client.GetServerApiVersion() == (0, "1.0.0.0")


def test_set_velocity_outside_a_walking_state_is_refused_and_stops_nothing(twin):
    proc, client, odom, _ = twin
    assert client.SetFsmId(1) == 0
    p0 = _settled_position(odom)
    assert client.SetVelocity(0.3, 0.0, 0.0, 1.0) == CODE_NOT_WALKING
    time.sleep(0.3)
    np.testing.assert_allclose(odom.position(), p0, atol=1e-9)
    assert proc.commands("SetVelocity")[-1]["code"] == CODE_NOT_WALKING
    assert client.SetFsmId(706) == 0 and client.SetFsmId(500) == 0


def test_lowstate_carries_the_joints_and_pelvis_imu_in_the_official_order(twin):
    _, _, odom, low = twin
    from traj_vln_mj.robot.constants import G1

    msg = low.msg
    # the kinematic plant's posture task holds the arms at the stand pose (elbows 1.28 rad); its
    # stepping gait bends the knees (positive); every slot 0..28 is within its joint's range
    for i, name in enumerate(G1.JOINT_NAMES):
        lo, hi = G1.JOINT_LIMITS[name]
        assert lo <= msg.motor_state[i].q <= hi, name
    elbow_r = G1.JOINT_NAMES.index("right_elbow_joint")
    assert msg.motor_state[elbow_r].q == pytest.approx(1.28, abs=0.05)
    assert msg.motor_state[G1.JOINT_NAMES.index("left_knee_joint")].q > 0.1
    assert all(msg.motor_state[i].q == 0.0 for i in range(29, 35))
    assert abs(msg.imu_state.rpy[0]) < 1e-3 and abs(msg.imu_state.rpy[1]) < 1e-3
    yaw = float(odom.msg.imu_state.rpy[2])
    assert math.isclose(float(msg.imu_state.rpy[2]), yaw, abs_tol=0.05)
    assert odom.msg.body_height == pytest.approx(G1.STAND_PELVIS_HEIGHT, abs=0.01)


def test_frames_round_trip_through_the_npz_transport():
    from traj_vln_mj.geometry import Intrinsics
    from traj_vln_mj.sensors import Frame
    from traj_vln_mj.twin_frames import decode_frame, encode_frame, frame_identity

    k = Intrinsics(fx=50.0, fy=51.0, cx=15.5, cy=11.5, width=32, height=24)
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.3, 3.0, (24, 32)).astype(np.float32)
    depth[0, 0] = np.nan
    world_T_cam = np.eye(4)
    world_T_cam[:3, 3] = (1.0, 2.0, 1.2)
    frame = Frame(
        camera="head",
        rgb=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        depth=depth,
        intrinsics=k,
        world_T_cam=world_T_cam,
        time=3.5,
    )
    base_T_cam = np.eye(4)
    base_T_cam[2, 3] = 1.25
    payload = encode_frame(frame, base_T_cam, domain=7, instance="abc")
    assert frame_identity(payload) == (7, "abc")  # every frame says which twin rendered it
    back = decode_frame(payload)
    np.testing.assert_array_equal(back.rgb, frame.rgb)
    np.testing.assert_array_equal(back.depth, frame.depth)  # NaN where NaN
    np.testing.assert_array_equal(back.world_T_cam, world_T_cam)
    np.testing.assert_array_equal(back.base_T_cam, base_T_cam)
    assert back.intrinsics == k and back.time == 3.5 and back.camera == "head"


def test_frame_server_serves_both_cameras_and_names_them_for_an_unknown_one(twin):
    proc, _, odom, _ = twin
    from traj_vln_mj.geometry import invert_transform, world_T_base_from_pose2d
    from traj_vln_mj.sensors import FrameSource
    from traj_vln_mj.twin_frames import FrameTransportError, TwinFrames

    frames = TwinFrames(proc.frames_url)
    assert isinstance(frames, FrameSource)
    assert set(frames.cameras) == {"head", "neck"}
    neck = frames.frame("neck", depth=False)
    assert neck.rgb.shape == (neck.intrinsics.height, neck.intrinsics.width, 3)
    assert np.isnan(neck.depth).all()
    # the frame's true pose is the odometry pose (the kinematic plant's odometry is exact)
    x, y = odom.position()
    yaw = float(odom.msg.imu_state.rpy[2])
    world_T_base = world_T_base_from_pose2d(x, y, yaw)
    np.testing.assert_allclose(
        invert_transform(world_T_base) @ neck.world_T_cam, neck.base_T_cam, atol=1e-3
    )
    with pytest.raises(FrameTransportError, match="unknown camera 'left'; known cameras: head"):
        frames.frame("left")


def test_twin_help_offers_only_the_plants_it_runs_and_refuses_sdk():
    import subprocess
    import sys

    base = [sys.executable, "-m", "traj_vln_mj.twin", "plain_room", "--domain", str(DOMAIN)]
    helped = subprocess.run([*base, "--help"], capture_output=True, text=True, timeout=120)
    assert helped.returncode == 0
    plant_line = next(line for line in helped.stdout.splitlines() if "--plant" in line)
    assert "kinematic" in plant_line and "sdk" not in plant_line
    res = subprocess.run(
        [*base, "--plant", "sdk", "--out", "unused"], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 2 and "invalid choice 'sdk'" in res.stderr
