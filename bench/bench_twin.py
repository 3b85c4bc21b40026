"""The DDS twin's rates and latencies, measured from a client process on loopback.

    python bench/bench_twin.py [--scene plain_room] [--seconds 3] [--domain N]

Starts ``python -m traj_vln_mj.twin`` as a subprocess and, from this process (the SDK's own
subscribers and ``LocoClient``), measures: the received rates of ``rt/odommodestate`` and
``rt/lowstate`` against the twin's configured rate (the baseline), the ``GetFsmId`` round trip
against the same round trip to a trivial SDK server in this process (the DDS baseline), and a head
RGB-D frame fetched over the frame server. Prints ``name: value`` lines and the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="plain_room")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--domain", type=int, default=200 + os.getpid() % 30)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    args = parser.parse_args()
    from traj_vln_mj.extras import missing_extra

    skip = missing_extra("g1")
    if skip is not None:
        print(f"skipped every twin figure: {skip}")
        return 0

    from unitree_sdk2py.core.channel import ChannelFactoryInitialize, ChannelSubscriber
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
    from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
    from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_
    from unitree_sdk2py.rpc.client import Client
    from unitree_sdk2py.rpc.server import Server

    out = Path(f"/tmp/bench_twin_{os.getpid()}")
    cmd = [
        sys.executable, "-m", "traj_vln_mj.twin", args.scene, "--iface", "lo",
        "--domain", str(args.domain), "--out", str(out), "--frames-port", "0",
        "--rate-hz", str(args.rate_hz),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready = None
        for line in proc.stdout:
            if line.startswith("{") and '"ready"' in line:
                ready = json.loads(line)
                break
        if ready is None:
            print("error: the twin did not start", file=sys.stderr)
            return 1
        ChannelFactoryInitialize(args.domain, "lo")
        counts = {"odom": 0, "low": 0}
        lock = threading.Lock()

        def counter(key):
            def on(_msg) -> None:
                with lock:
                    counts[key] += 1

            return on

        subs = [ChannelSubscriber("rt/odommodestate", SportModeState_),
                ChannelSubscriber("rt/lowstate", LowState_)]  # fmt: skip
        subs[0].Init(counter("odom"), 1)
        subs[1].Init(counter("low"), 1)
        time.sleep(1.0)
        with lock:
            c0 = dict(counts)
        t0 = time.monotonic()
        time.sleep(args.seconds)
        with lock:
            c1 = dict(counts)
        elapsed = time.monotonic() - t0

        class Echo(Server):
            def Init(self) -> None:  # noqa: N802 - the SDK's name
                self._SetApiVersion("1.0.0.0")
                self._RegistHandler(7001, lambda p: (0, '{"data": 0}'), False)

        echo = Echo("bench_echo")
        echo.Init()
        echo.Start(False)
        echo_client = Client("bench_echo")
        echo_client._RegistApi(7001, 0)
        client = LocoClient()
        client.SetTimeout(3.0)
        client.Init()

        def round_trip(c) -> float:
            samples = []
            for _ in range(50):
                t = time.perf_counter()
                code, _ = c._Call(7001, "{}")
                samples.append(time.perf_counter() - t)
                assert code == 0, code
            return 1000 * statistics.median(samples)

        from traj_vln_mj.twin_frames import TwinFrames

        frames = TwinFrames(ready["frames_url"])
        fetch = []
        for _ in range(5):
            t = time.perf_counter()
            frames.frame("head", depth=True)
            fetch.append(time.perf_counter() - t)
        print(f"twin_rate_hz_configured: {args.rate_hz:.1f}")
        print(f"odommodestate_hz: {(c1['odom'] - c0['odom']) / elapsed:.1f}")
        print(f"lowstate_hz: {(c1['low'] - c0['low']) / elapsed:.1f}")
        print(f"rpc_round_trip_ms_twin: {round_trip(client):.3f}")
        print(f"rpc_round_trip_ms_inprocess_echo: {round_trip(echo_client):.3f}")
        print(f"frame_fetch_ms_head_rgbd: {1000 * statistics.median(fetch):.1f}")
        print(f"load_average_1min: {os.getloadavg()[0]:.2f}")
        return 0
    finally:
        proc.terminate()
        proc.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
