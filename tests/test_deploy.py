"""deploy: the episode loop over the SDK base against the DDS twin (real DDS on loopback), with a
tiny VLM behind the planner server; its safety behaviour (dry run, refusal outside walking, the
planner watchdog, Ctrl-C) checked on what the TWIN received."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.tiny_support import tiny_card
from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin, wait_until
from traj_vln_mj.deploy import Watchdog, WatchedPlanner
from traj_vln_mj.outcomes import BAD_INPUT_EXIT, INTERRUPTED_EXIT, RUN_EXIT_CODES, Termination

MOUNTS = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"

# -- the watchdog (no DDS) -------------------------------------------------------------------------


class _FakeBase:
    def __init__(self) -> None:
        self.stops: list[float] = []
        self.age = 0.0

    def stop(self) -> int:
        self.stops.append(time.monotonic())
        return 0

    def halt(self, reason: str) -> int:
        self.halted = reason
        return self.stop()

    def odometry_age(self) -> float:
        return self.age


class _SlowPlanner:
    name = "slow"

    def stage1(self, request) -> str:
        time.sleep(0.4)
        return "STOP"


def test_watchdog_stops_once_when_the_planner_is_silent_past_its_timeout():
    base = _FakeBase()
    planner = WatchedPlanner(_SlowPlanner())
    dog = Watchdog(base, planner, planner_timeout=0.15, odom_timeout=10.0, period=0.01).start()
    try:
        t0 = time.monotonic()
        assert planner.stage1(None) == "STOP"
        time.sleep(0.1)
    finally:
        dog.close()
    assert len(base.stops) == 1  # once per silent call
    assert 0.15 <= base.stops[0] - t0 < 0.4
    assert planner.name == "slow"  # everything else passes through


def test_watchdog_stops_when_odometry_goes_stale_and_rearms_when_fresh():
    base = _FakeBase()
    dog = Watchdog(
        base, WatchedPlanner(_SlowPlanner()), planner_timeout=10.0, odom_timeout=0.5, period=0.01
    ).start()
    try:
        base.age = 0.7
        assert wait_until(lambda: len(base.stops) == 1, 1.0)
        time.sleep(0.05)
        assert len(base.stops) == 1
        base.age = 0.0
        time.sleep(0.05)
        base.age = 0.9
        assert wait_until(lambda: len(base.stops) == 2, 1.0)
        assert [e["kind"] for e in dog.events] == ["odom_timeout", "odom_timeout"]
    finally:
        dog.close()


def test_watchdog_halts_the_base_once_when_the_planner_server_is_gone():
    base = _FakeBase()
    alive = [True]
    dog = Watchdog(
        base,
        WatchedPlanner(_SlowPlanner()),
        planner_timeout=10.0,
        odom_timeout=10.0,
        health=lambda: alive[0],
        period=0.01,
        health_period=0.05,
    ).start()
    try:
        time.sleep(0.2)
        assert base.stops == []
        alive[0] = False
        assert wait_until(lambda: len(base.stops) == 1, 1.0)
        time.sleep(0.2)
        assert len(base.stops) == 1 and "does not answer" in base.halted
        assert [e["kind"] for e in dog.events] == ["planner_lost"]
    finally:
        dog.close()


def test_deploy_refuses_speed_caps_above_the_followers_limits_before_sending(tmp_path):
    require_sdk()
    res = subprocess.run(
        [sys.executable, "-m", "traj_vln_mj.deploy", "go", "--planner", "http://127.0.0.1:9",
         "--mounts", str(MOUNTS), "--iface", IFACE, "--domain", str(DOMAIN), "--max-vx", "0.9",
         "--camera", "twin",
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == BAD_INPUT_EXIT
    assert res.stderr.strip() == (
        "error: sdk base max_vx 0.9 exceeds the follower's max_vx 0.5; give a cap at most the "
        "follower's limit"
    )
    assert not (tmp_path / "run").exists()


def test_watched_planner_interrupts_before_a_call_and_after_an_answer():
    planner = WatchedPlanner(_SlowPlanner())
    planner.interrupt_requested = True
    with pytest.raises(KeyboardInterrupt):
        planner.stage1(None)
    assert planner.busy_for() == 0.0  # the planner was not asked

    class _Flagging(_SlowPlanner):
        def stage1(self, request) -> str:
            watched.interrupt_requested = True  # Ctrl-C while the planner thinks
            return "STOP"

    watched = WatchedPlanner(_Flagging())
    with pytest.raises(KeyboardInterrupt):
        watched.stage1(None)


# -- against the twin ------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(card: Path) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "traj_vln_mj.serve", "--planner", str(card), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"

    def healthy() -> bool:
        try:
            with urllib.request.urlopen(url + "/health", timeout=1) as r:
                return r.status == 200
        except OSError:
            return False

    if not wait_until(healthy, 120.0, 0.2):
        proc.kill()
        raise RuntimeError("planner server did not start")
    return proc, url


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    require_sdk()
    card = tiny_card(tmp_path_factory, "qwen3vl")
    twin = start_twin(
        tmp_path_factory.mktemp("deploy_twin"),
        "plain_room",
        "--start",
        "2",
        "2",
        "0",
        "--fsm",
        "500",
    )
    server, url = _start_server(card)
    try:
        yield twin, url, card
    finally:
        server.kill()
        server.wait()
        twin.stop()


def _deploy(twin, planner: str, out: Path, *extra: str) -> subprocess.Popen:
    cmd = [
        sys.executable, "-m", "traj_vln_mj.deploy", "walk to the door",
        "--planner", planner, "--mounts", str(MOUNTS), "--iface", IFACE,
        "--domain", str(DOMAIN), "--camera", "twin", "--frames-url", twin.frames_url,
        "--out", str(out), "--odom-timeout", "2.0", "--max-wz", "0.8", *extra,
    ]  # fmt: skip
    # (a lenient odometry timeout: the test machine's load must not end the episode)
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _velocities_since(twin, n0: int) -> list[dict]:
    return twin.commands("SetVelocity")[n0:]


#: How much earlier than deploy's own stamp of its first call the twin may have logged it (s).
RUN_START_MARGIN_S = 0.5


def _velocities_of_run(twin, n0: int, run_dir: Path) -> list[dict]:
    """The twin's SetVelocity log since ``n0`` from this run's first command on: a call that an
    earlier test's deploy sent and the twin answered late (unanswered within rpc_timeout under
    load; its StopMove followed it) can be logged after ``n0``, before this run's first command.
    Both clocks are this machine's epoch seconds (``deploy.json``'s ``sent[].wall``, stamped when
    the call returned, at most ``rpc_timeout`` (one control period) after the twin logged it; the
    twin's ``wall``); a run's first command comes seconds after its start (imports, preflight,
    the first planner call), so RUN_START_MARGIN_S keeps it and drops what came before."""
    sent = json.loads((run_dir / "deploy.json").read_text())["sent"]
    got = _velocities_since(twin, n0)
    if not sent:
        return got
    first = float(sent[0]["wall"]) - RUN_START_MARGIN_S
    return [c for c in got if float(c["wall"]) >= first]


def _is_stop_move(c: dict) -> bool:
    return c["params"]["velocity"] == [0.0, 0.0, 0.0] and c["params"]["duration"] == 1.0


@pytest.mark.slow
def test_deploy_with_the_twin_sends_every_twist_of_its_episode_in_order(rig, tmp_path):
    twin, url, _ = rig
    n0 = len(twin.commands("SetVelocity"))
    proc = _deploy(twin, url, tmp_path / "run", "--max-calls", "3")
    out, err = proc.communicate(timeout=240)
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    termination = Termination(episode["termination"])
    assert proc.returncode == RUN_EXIT_CODES[termination], err
    assert termination in (Termination.MAX_CALLS, Termination.STOP), err
    twists = [v[1:] for v in episode["twists"]["values"]]
    assert twists, f"the tiny planner moved nothing: {err}"
    got = _velocities_of_run(twin, n0, tmp_path / "run")
    sent = json.loads((tmp_path / "run" / "deploy.json").read_text())["sent"]
    # the twin received exactly what the base sent, in order (watchdog StopMoves included) ...
    assert [c["params"]["velocity"] for c in got] == [s["twist"] for s in sent]
    assert [c["params"]["duration"] for c in got] == [s["duration"] for s in sent]
    assert all(c["code"] == 0 for c in got)
    assert _is_stop_move(got[-1])  # StopMove on the way out
    # ... and the base sent every twist of the episode (valid 0.25 s each), in order, unchanged
    # (the follower's limits are the caps)
    received = [c["params"]["velocity"] for c in got if c["params"]["duration"] == 0.25]
    assert len(received) == len(twists)
    np.testing.assert_allclose(received, twists, atol=1e-9)
    assert len(episode["odometry"]["values"]) == len(twists) + 1


@pytest.mark.slow
def test_deploy_dry_run_sends_nothing_to_the_twin(rig, tmp_path):
    twin, url, _ = rig
    n0 = len(twin.commands("SetVelocity"))
    args = ["--dry-run", "--max-calls", "2", "--max-steps-per-call", "3", "--rerun"]
    proc = _deploy(twin, url, tmp_path / "run", *args)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode in RUN_EXIT_CODES.values(), err
    log = json.loads((tmp_path / "run" / "deploy.json").read_text())
    assert log["dry_run"] and log["sent"] and all(c["code"] is None for c in log["sent"])
    assert _velocities_since(twin, n0) == []
    assert (tmp_path / "run" / "episode.rrd").stat().st_size > 0  # deploy --rerun


@pytest.mark.slow
def test_deploy_refuses_outside_a_walking_state_naming_it(rig, tmp_path):
    twin, url, _ = rig
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

    ChannelFactoryInitialize(DOMAIN, IFACE)
    client = LocoClient()
    client.SetTimeout(3.0)
    client.Init()
    assert client.SetFsmId(3) == 0
    try:
        n0 = len(twin.commands("SetVelocity"))
        proc = _deploy(twin, url, tmp_path / "run")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == BAD_INPUT_EXIT
        assert "FSM state 3, not a walking state" in err
        assert len(err.strip().splitlines()) == 1
        assert _velocities_since(twin, n0) == []
    finally:
        assert client.SetFsmId(706) == 0 and client.SetFsmId(500) == 0


def _wait_first_motion(twin, n0: int, proc, timeout: float = 180.0) -> None:
    ok = wait_until(
        lambda: (
            any(not _is_stop_move(c) for c in _velocities_since(twin, n0))
            or proc.poll() is not None
        ),
        timeout,
        0.05,
    )
    assert ok and proc.poll() is None, "deploy ended before it moved"


@pytest.mark.slow
def test_killing_the_planner_server_mid_episode_stops_the_robot(rig, tmp_path):
    twin, _, card = rig
    server, url = _start_server(card)
    try:
        n0 = len(twin.commands("SetVelocity"))
        proc = _deploy(twin, url, tmp_path / "run", "--planner-timeout", "3", "--max-calls", "40")
        _wait_first_motion(twin, n0, proc)
        killed = time.time()
        server.kill()
        _, err = proc.communicate(timeout=60)
    finally:
        server.kill()
        server.wait()
    stops = [c for c in _velocities_since(twin, n0) if _is_stop_move(c) and c["wall"] >= killed]
    assert stops, err
    assert stops[0]["wall"] - killed <= 3 + 1
    assert proc.returncode == RUN_EXIT_CODES[Termination.PLANNER_ERROR], err


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_then_exits_within_a_second_recorded_as_what_it_was(rig, tmp_path, signum):
    twin, url, _ = rig
    n0 = len(twin.commands("SetVelocity"))
    proc = _deploy(twin, url, tmp_path / "run", "--max-calls", "40")
    _wait_first_motion(twin, n0, proc)
    sent = time.time()
    os.kill(proc.pid, signum)
    _, err = proc.communicate(timeout=60)
    exited = time.time()
    assert proc.returncode == INTERRUPTED_EXIT, err
    stops = [c for c in _velocities_since(twin, n0) if _is_stop_move(c) and c["wall"] >= sent]
    assert stops and stops[0]["wall"] - sent < 1.0, err
    later = [c for c in _velocities_since(twin, n0) if c["wall"] > stops[-1]["wall"]]
    assert later == []  # nothing after the StopMove
    # exit within 1 s of the StopMove (x3 for a loaded machine; the interpreter's start-up and
    # teardown are in it too), with episode.json complete and the signal recorded
    assert exited - stops[0]["wall"] < 3 * 1.0, err
    name = signal.Signals(signum).name
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    assert episode["termination"] == "interrupted" and episode["signal"] == name
    assert json.loads((tmp_path / "run" / "deploy.json").read_text())["signal"] == name


@pytest.mark.slow
def test_preflight_runs_every_check_and_moves_nothing(rig, tmp_path):
    twin, url, _ = rig
    n0 = len(twin.commands())
    proc = _deploy(twin, url, tmp_path / "run", "--preflight")
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err
    assert "preflight: every check passed; nothing was sent" in err
    assert [c for c in twin.commands()[n0:] if c.get("name") != "GetFsmId"] == []
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_lost_odometry_stops_the_robot_and_ends_the_episode(rig, tmp_path):
    twin, url, _ = rig
    n0 = len(twin.commands("SetVelocity"))
    proc = _deploy(twin, url, tmp_path / "run", "--max-calls", "40", "--odom-timeout", "0.5")
    _wait_first_motion(twin, n0, proc)
    paused = time.time()
    twin.proc.send_signal(signal.SIGSTOP)  # the robot goes silent: no odometry, no answers
    try:
        time.sleep(2.0)
    finally:
        twin.proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    log = json.loads((tmp_path / "run" / "deploy.json").read_text())
    assert "odom_timeout" in [e["kind"] for e in log["watchdog"]], err
    assert "odometry" in log["error"]
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    assert episode["termination"] == "robot_error"  # the record is kept
    # the StopMoves sent while it was silent reach the twin once it listens again
    assert wait_until(
        lambda: any(_is_stop_move(c) and c["wall"] >= paused for c in _velocities_since(twin, n0)),
        10.0,
    )


@pytest.mark.slow
def test_deploy_runs_a_controller_named_module_class_and_clips_it_to_the_caps(rig, tmp_path):
    """``deploy --controller tests.controllers_support:CreepController``: the twin receives the
    test controller's own twists, clipped by deploy's ``--max-vx`` cap, and the run folder
    records the controller with its settings."""
    twin, url, _ = rig
    cfg = tmp_path / "creep.toml"
    cfg.write_text("vx = 0.45\nsteps = 2\n")
    n0 = len(twin.commands("SetVelocity"))
    extra = ["--max-calls", "3", "--max-vx", "0.3"]
    controller = ["--controller", "tests.controllers_support:CreepController"]
    proc = _deploy(
        twin, url, tmp_path / "run", *extra, *controller, "--controller-config", str(cfg)
    )
    _, err = proc.communicate(timeout=240)
    assert proc.returncode in RUN_EXIT_CODES.values(), err
    episode = json.loads((tmp_path / "run" / "episode.json").read_text())
    recorded = episode["config"]["controller"]
    assert recorded["class"] == "tests.controllers_support:CreepController", recorded
    assert recorded["settings"]["vx"] == 0.45
    moving = [
        c["params"]["velocity"]
        for c in _velocities_of_run(twin, n0, tmp_path / "run")
        if any(abs(v) > 0 for v in c["params"]["velocity"])
    ]
    recorded_moving = [v[1:] for v in episode["twists"]["values"] if any(abs(x) > 0 for x in v[1:])]
    assert recorded_moving, f"the tiny planner moved nothing: {err}"
    assert len(moving) == len(recorded_moving), err  # every one the controller sent, and no other
    np.testing.assert_allclose(moving, [[0.3, 0.0, 0.0]] * len(moving), atol=1e-9)
