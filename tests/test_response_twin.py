"""The response plant through the robot's own interface (the DDS twin, the SDK's LocoClient, no
project code on the client side) shows the field report: 0.12 m/s moves nothing in 3 s; 0.3 m/s
starts moving after 0.25-1.0 s; the settled speed is 60-110 % of the command."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tests.twin_support import DOMAIN, IFACE, require_sdk, start_twin, wait_until


class _Odometry:
    """Every ``rt/odommodestate`` sample with its arrival time (monotonic seconds)."""

    def __init__(self) -> None:
        from unitree_sdk2py.core.channel import ChannelSubscriber
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_

        self.samples: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        self._sub = ChannelSubscriber("rt/odommodestate", SportModeState_)
        self._sub.Init(self._on, 10)

    def _on(self, msg) -> None:
        with self._lock:
            self.samples.append((time.monotonic(), float(msg.position[0]), float(msg.position[1])))

    def since(self, t0: float) -> np.ndarray:
        with self._lock:
            return np.array([s for s in self.samples if s[0] >= t0]).reshape(-1, 3)

    def position(self) -> np.ndarray:
        with self._lock:
            return np.array(self.samples[-1][1:])


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    require_sdk()
    from unitree_sdk2py.core.channel import ChannelFactoryInitialize
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

    proc = start_twin(
        tmp_path_factory.mktemp("twin"),
        "plain_room",
        "--plant",
        "response",
        "--start",
        "2",
        "2",
        "0",
    )
    try:
        ChannelFactoryInitialize(DOMAIN, IFACE)
        client = LocoClient()
        client.SetTimeout(3.0)
        client.Init()
        odom = _Odometry()
        assert wait_until(lambda: len(odom.samples) > 0, 10.0)
        assert client.SetFsmId(706) == 0 and client.SetFsmId(500) == 0  # stand up, then walk
        yield client, odom
    finally:
        proc.stop()


def test_dead_band_speed_moves_nothing_in_three_seconds(twin):
    client, odom = twin
    p0 = odom.position()
    assert client.SetVelocity(0.12, 0.0, 0.0, 864000.0) == 0  # Move(0.12, 0, 0, True)
    time.sleep(3.0)
    assert client.SetVelocity(0.0, 0.0, 0.0) == 0  # StopMove()
    time.sleep(0.5)
    assert np.linalg.norm(odom.position() - p0) < 1e-3


def test_start_latency_and_settled_speed(twin):
    client, odom = twin
    time.sleep(0.5)
    p0 = odom.position()
    t0 = time.monotonic()
    assert client.SetVelocity(0.3, 0.0, 0.0, 864000.0) == 0  # Move(0.3, 0, 0, True)
    time.sleep(4.0)
    assert client.SetVelocity(0.0, 0.0, 0.0) == 0  # StopMove()
    run = odom.since(t0)
    moved = np.linalg.norm(run[:, 1:] - p0, axis=1)
    assert moved.max() > 0.5  # it walked
    onset = run[np.argmax(moved > 0.005), 0] - t0
    assert 0.25 <= onset <= 1.0
    last = run[run[:, 0] >= run[-1, 0] - 1.0]
    speed = np.linalg.norm(last[-1, 1:] - last[0, 1:]) / (last[-1, 0] - last[0, 0])
    assert 0.6 * 0.3 <= speed <= 1.1 * 0.3
