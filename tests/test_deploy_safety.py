"""deploy's stops, through the SDK base against the twin over real DDS on loopback: the stall
detector with a robot blocked by a wall (through the episode loop), the FSM leaving walking and a
motor error, a stale command after a paused robot, no false odometry-watchdog trips under an
injected load, and the refusals of two robots on one domain and of another twin's frames."""

from __future__ import annotations

import ctypes
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.twin_support import DOMAIN, IFACE, OTHER_DOMAIN, require_sdk, start_twin, wait_until
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.outcomes import BAD_INPUT_EXIT, Termination

MOUNTS = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"
#: The robot faces the room's far wall (y = 6): 0.2 m of free floor, then the wall.
WALL_START = ("3.0", "5.5", str(math.pi / 2))


def _hold_gil(seconds: float) -> None:
    """Hold the GIL for ``seconds`` in one C call (a slow render, a video encode): ``usleep``
    through ``ctypes.PyDLL``, which does not release the GIL."""
    ctypes.PyDLL(None).usleep(int(seconds * 1e6))


@pytest.fixture(scope="module")
def wall(tmp_path_factory):
    require_sdk()
    from traj_vln_mj.control.sdk_base import SdkBase, SdkBaseConfig

    twin = start_twin(
        tmp_path_factory.mktemp("wall"), "plain_room", "--start", *WALL_START, "--fsm", "500"
    )
    try:
        base = SdkBase(SdkBaseConfig(interface=IFACE, domain=DOMAIN, odom_timeout=0.5))
        base.wait_odometry(10.0)
        yield twin, base
    finally:
        twin.stop()


def _walking_again(base) -> None:
    for fsm in (1, 706, 500):
        base._watch_client.SetFsmId(fsm)
    assert base.fsm_id() == 500


class _Forward:
    """A planner that always looks down and draws a trajectory straight ahead."""

    name = "forward"
    coord_scale = 1.0

    def __init__(self) -> None:
        from traj_vln_mj.planners.base import ExecutionMode, ImageConfig

        self.images = ImageConfig()
        self.execution = ExecutionMode.TRAJECTORY

    def reset(self, instruction: str) -> None:
        pass

    def stage1(self, request) -> str:
        return "↓"

    def stage2(self, request) -> str:
        return "[0.5,0.45]"

    def close(self) -> None:
        pass


def test_a_robot_blocked_by_a_wall_stalls_three_times_and_the_episode_ends_stalled(wall):
    twin, base = wall
    from traj_vln_mj.control.stall import MAX_STALLS
    from traj_vln_mj.episode import EpisodeConfig, EpisodeIO, run_episode
    from traj_vln_mj.planners.base import ExecutionMode
    from traj_vln_mj.robot import PinocchioCameras, load_mounts
    from traj_vln_mj.twin_frames import TwinFrames

    mounts = load_mounts(MOUNTS)
    io = EpisodeIO(
        plant=base,
        frames=TwinFrames(twin.frames_url),
        cameras=PinocchioCameras(mounts=mounts),
        mounts=mounts,
        believed=True,
        scene=None,
    )
    n0 = len(twin.commands("SetVelocity"))
    config = EpisodeConfig(max_calls=6, execution=ExecutionMode.TRAJECTORY, max_steps_per_call=60)
    t0 = time.monotonic()
    result = run_episode(io, _Forward(), config, instruction="walk into the wall", video=False)
    wall_s = time.monotonic() - t0
    assert result.termination is Termination.STALLED and Termination.STALLED.exit_code == 8
    assert len(result.calls) == MAX_STALLS
    assert all("stalled" in c.executed for c in result.calls)
    # each stall is found within latency + start hold + the 1 s window of blocked motion (plus
    # the 0.2 m the robot could still walk): 3 x (0.5 + 1.0 + 0.5) s; x3 for a loaded machine
    assert wall_s < 3 * 3 * 2.0
    sent = twin.commands("SetVelocity")[n0:]
    stops = [i for i, c in enumerate(sent) if c["params"] == {"velocity": [0.0, 0.0, 0.0],
                                                              "duration": 1.0}]  # fmt: skip
    assert len(stops) >= MAX_STALLS  # a StopMove after each stall
    moved = np.linalg.norm(result.odometry[-1, 1:3] - result.odometry[0, 1:3])
    assert moved < 0.3  # the wall held it


def test_the_fsm_leaving_walking_or_a_motor_error_halts_the_base_for_good(wall):
    twin, base = wall
    from traj_vln_mj.control.sdk_base import SdkLinkError
    from traj_vln_mj.deploy import Watchdog, WatchedPlanner, robot_state_problem

    faults = (
        ({"fsm": 1}, "the robot left walking: FSM state 1"),
        ({"motor": 4, "word": 2}, "motor error on rt/lowstate (slot 4"),
    )
    for fault, expected in faults:
        base.reset(np.zeros(3))
        dog = Watchdog(
            base,
            WatchedPlanner(_Forward()),
            planner_timeout=20.0,
            odom_timeout=2.0,
            robot_check=lambda: robot_state_problem(base, (200, 500, 501, 801)),
            period=0.02,
            robot_period=0.05,
        ).start()
        try:
            n0 = len(twin.commands("SetVelocity"))
            twin.fault(**fault)  # the remote's damp button; a motor fault
            assert wait_until(lambda d=dog: d.events, 3 * 1.0)
        finally:
            dog.close()
        assert dog.events[0]["kind"] == "robot_state" and expected in dog.events[0]["detail"]
        assert base.halted and expected in base.halted
        with pytest.raises(SdkLinkError, match="the robot was stopped"):
            base.apply(Twist(0.3, 0.0, 0.0), 0.1)
        stop = twin.commands("SetVelocity")[n0:]
        assert stop and stop[0]["params"]["velocity"] == [0.0, 0.0, 0.0]
        if "motor" in fault:
            twin.fault(motor=4, word=0)
        else:
            _walking_again(base)


def test_no_command_older_than_a_control_period_runs_after_a_paused_robot(wall):
    twin, base = wall
    from traj_vln_mj.control.sdk_base import SdkLinkError

    _walking_again(base)
    base.reset(np.zeros(3))
    base.send(Twist(0.0, 0.0, 0.6))
    twin.proc.send_signal(signal.SIGSTOP)  # the robot's computer stalls for 2 s
    try:
        with pytest.raises(SdkLinkError, match="did not answer 3 SetVelocity calls"):
            for _ in range(3):
                base.send(Twist(0.0, 0.0, 0.6))  # each unanswered: StopMove right behind it
    finally:
        twin.proc.send_signal(signal.SIGCONT)
    assert wait_until(lambda: base.odometry_age() < 0.2, 10.0)
    time.sleep(0.5)  # whatever was queued has been executed
    yaw0 = base.odometry()[2]
    time.sleep(0.3)
    assert base.odometry()[2] == pytest.approx(yaw0, abs=1e-6)  # nothing in force
    last = twin.commands("SetVelocity")[-1]
    assert last["params"]["velocity"] == [0.0, 0.0, 0.0]  # the queued stale turn was replaced
    assert all(s.code in (0, 3104) for s in base.sent[-8:])


def test_odometry_is_never_stale_to_the_watchdog_under_gil_bursts_and_a_slow_render(wall):
    twin, base = wall
    from unitree_sdk2py.core.channel import ChannelSubscriber
    from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_

    from traj_vln_mj.deploy import Watchdog, WatchedPlanner

    # a listener callback on the same topic in this process (the SDK's own subscribers are
    # such): DDS's receive thread blocks on the GIL in it, holding back every reader's samples
    listener = ChannelSubscriber("rt/odommodestate", SportModeState_)
    listener.Init(lambda _msg: None, 1)
    base.reset(np.zeros(3))
    dog = Watchdog(
        base, WatchedPlanner(_Forward()), planner_timeout=20.0, odom_timeout=0.5, period=0.02
    ).start()
    stop = threading.Event()

    def bursts() -> None:  # another thread holding the GIL 0.45 s at a time
        while not stop.is_set():
            _hold_gil(0.45)
            time.sleep(0.01)

    hog = threading.Thread(target=bursts, daemon=True)
    hog.start()
    try:
        ages = []
        for _ in range(4):
            _hold_gil(0.8)  # the main thread in a slow render: 0.8 s > odom_timeout
            ages.append(base.odometry_age())
            base.odometry()  # not stale to the loop either
    finally:
        stop.set()
        hog.join()
        dog.close()
        listener.Close()
    assert max(ages) < 0.5, ages
    assert [e for e in dog.events if e["kind"] == "odom_timeout"] == []


def test_a_gil_gap_right_after_a_sample_was_taken_never_reads_as_stale_odometry():
    # the race the watchdog met under load: it takes a fresh sample, loses the GIL to a 0.8 s
    # render, then reads the clock; the age is measured from a clock read BEFORE the poll
    from traj_vln_mj.control.sdk_base import SdkBase, SdkBaseConfig

    class _Base:
        config = SdkBaseConfig(odom_timeout=0.5)
        _lock = threading.Lock()
        _odom = object()
        _odom_at = 0.0

        def poll(self) -> None:
            self._odom_at = time.monotonic()  # a sample arrived and was taken ...
            _hold_gil(0.8)  # ... then this thread lost the GIL for 0.8 s

    odom, age = SdkBase._odometry_and_age(_Base())
    assert age == 0.0


def _deploy(frames_url: str, out: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "traj_vln_mj.deploy", "go", "--planner", "http://127.0.0.1:9",
           "--mounts", str(MOUNTS), "--iface", IFACE, "--domain", str(DOMAIN),
           "--camera", "twin", "--frames-url", frames_url, "--out", str(out), *extra]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240)


def test_deploy_refuses_two_robots_on_one_domain_and_sends_neither_anything(wall, tmp_path):
    twin, _ = wall
    second = start_twin(tmp_path / "second", "plain_room", "--fsm", "500")
    try:
        n0, m0 = len(twin.commands("SetVelocity")), len(second.commands("SetVelocity"))
        res = _deploy(twin.frames_url, tmp_path / "run")
        assert res.returncode == BAD_INPUT_EXIT, res.stderr
        (line,) = res.stderr.strip().splitlines()
        assert f"2 writers publish rt/odommodestate on DDS domain {DOMAIN}" in line
        assert twin.commands("SetVelocity")[n0:] == second.commands("SetVelocity")[m0:] == []
    finally:
        second.stop()


def test_deploy_refuses_the_frames_of_another_twin(wall, tmp_path):
    twin, _ = wall
    other = start_twin(tmp_path / "other", "apartment_1", "--fsm", "500", domain=OTHER_DOMAIN)
    try:
        assert wait_until(lambda: not _deploy_writers_busy(), 15.0)
        n0 = len(twin.commands("SetVelocity"))
        res = _deploy(other.frames_url, tmp_path / "run")
        assert res.returncode == BAD_INPUT_EXIT, res.stderr
        (line,) = res.stderr.strip().splitlines()
        assert f"twin on DDS domain {OTHER_DOMAIN}, but deploy commands domain {DOMAIN}" in line
        assert twin.commands("SetVelocity")[n0:] == []
    finally:
        other.stop()


def _deploy_writers_busy() -> bool:
    """True while a second odometry writer (a twin just stopped) is still on the domain."""
    from traj_vln_mj.control.sdk_base import topic_writers

    return len(topic_writers("rt/odommodestate", 0.2)) > 1
