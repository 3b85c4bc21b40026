"""The DDS twin's topic rates and RPC latency, and deploy's odometry watchdog under load.

    python bench/bench_twin.py [--scene plain_room] [--seconds 3] [--deploys 10] [--domain N]

Starts ``python -m traj_vln_mj.twin`` as a subprocess and, from this process (the SDK's own
subscribers and ``LocoClient``), measures the received rates of ``rt/odommodestate``,
``rt/lf/odommodestate``, ``rt/lowstate`` and the FSM state topic (``rt/sportmodestate``) against
the twin's configured rates (the baseline, printed beside them), and the ``GetFsmId`` round trip
against the same round trip to a trivial SDK server in this process (the DDS baseline).

Then ``--deploys`` deploys (the tiny random VLM behind ``python -m traj_vln_mj.serve``, two calls
each, video on) run one after the other against the twin while an ``eval`` of the teacher runs
beside them (the load a shared machine has), and ``false_watchdog_trips`` counts the odometry
watchdog events in their ``deploy.json`` files (the twin publishes throughout: every trip is
false; target 0). ``--deploys 0`` skips that part. Prints ``name: value`` lines and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TOPICS = (
    ("odommodestate_hz", "rt/odommodestate", "odom_hz"),
    ("lf_odommodestate_hz", "rt/lf/odommodestate", "lf_odom_hz"),
    ("lowstate_hz", "rt/lowstate", "lowstate_hz"),
    ("fsm_state_hz", "rt/sportmodestate", "fsm_hz"),
)


def _start_twin(args, out: Path) -> tuple[subprocess.Popen, dict]:
    cmd = [
        sys.executable, "-m", "traj_vln_mj.twin", args.scene, "--iface", "lo",
        "--domain", str(args.domain), "--out", str(out), "--frames-port", "0", "--fsm", "500",
        "--start", "3.0", "3.0", "0.0",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:
        if line.startswith("{") and '"ready"' in line:
            return proc, json.loads(line)
    raise RuntimeError("the twin did not start")


def _rates(seconds: float) -> dict[str, float]:
    from unitree_sdk2py.core.channel import ChannelSubscriber
    from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_
    from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowState_

    from traj_vln_mj.twin_api import fsm_state_type

    types = {
        "rt/odommodestate": SportModeState_,
        "rt/lf/odommodestate": SportModeState_,
        "rt/lowstate": LowState_,
        "rt/sportmodestate": fsm_state_type(),
    }
    counts = dict.fromkeys(types, 0)
    lock = threading.Lock()
    subs = []
    for topic, msg_type in types.items():

        def on(_msg, topic=topic) -> None:
            with lock:
                counts[topic] += 1

        sub = ChannelSubscriber(topic, msg_type)
        sub.Init(on, 10)
        subs.append(sub)
    time.sleep(1.0)
    with lock:
        c0 = dict(counts)
    t0 = time.monotonic()
    time.sleep(seconds)
    with lock:
        c1 = dict(counts)
    elapsed = time.monotonic() - t0
    return {t: (c1[t] - c0[t]) / elapsed for t in types}


def _round_trips() -> tuple[float, float]:
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient
    from unitree_sdk2py.rpc.client import Client
    from unitree_sdk2py.rpc.server import Server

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

    def median_ms(c) -> float:
        samples = []
        for _ in range(50):
            t = time.perf_counter()
            code, _ = c._Call(7001, "{}")
            samples.append(time.perf_counter() - t)
            if code != 0:
                raise RuntimeError(f"GetFsmId answered {code}")
        return 1000 * statistics.median(samples)

    return median_ms(client), median_ms(echo_client)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_tiny(work: Path) -> tuple[subprocess.Popen, str]:
    from traj_vln_mj.tiny import write_tiny_card, write_tiny_checkpoint

    ckpt = write_tiny_checkpoint(work / "ckpt", "qwen3vl")
    card = write_tiny_card(work / "tiny.toml", ckpt, "qwen3vl")
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "traj_vln_mj.serve", "--planner", str(card), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            with urllib.request.urlopen(url + "/health", timeout=1) as r:
                if r.status == 200:
                    return proc, url
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the planner server did not start")


def _deploy_trips(args, ready: dict, work: Path) -> tuple[int, int, list[str]]:
    """(odometry watchdog trips, deploys run, terminations) over ``args.deploys`` deploys."""
    server, url = _serve_tiny(work)
    mounts = Path(__file__).resolve().parents[1] / "assets" / "g1" / "mounts.toml"
    stop_load = threading.Event()

    def eval_beside() -> None:  # an eval of the teacher, restarted until the deploys are done
        n = 0
        while not stop_load.is_set():
            n += 1
            load = subprocess.Popen(
                [sys.executable, "-m", "traj_vln_mj.eval", "plain_room",
                 "--out", str(work / f"eval_{n}"), "--planner", "teacher", "--workers", "1"],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            while load.poll() is None:
                if stop_load.wait(0.5):
                    load.terminate()
            load.wait(timeout=30)

    beside = threading.Thread(target=eval_beside, daemon=True)
    beside.start()
    trips, terminations = 0, []
    try:
        for i in range(args.deploys):
            out = work / f"deploy_{i}"
            subprocess.run(
                [sys.executable, "-m", "traj_vln_mj.deploy", "walk ahead", "--planner", url,
                 "--mounts", str(mounts), "--iface", "lo", "--domain", str(args.domain),
                 "--camera", "twin", "--frames-url", ready["frames_url"], "--out", str(out),
                 "--max-calls", "2", "--max-steps-per-call", "30"],
                capture_output=True, text=True, timeout=600,
            )  # fmt: skip
            log = (
                json.loads((out / "deploy.json").read_text())
                if (out / "deploy.json").exists()
                else {}
            )
            trips += sum(e["kind"] == "odom_timeout" for e in log.get("watchdog", []))
            episode = out / "episode.json"
            terminations.append(
                json.loads(episode.read_text())["termination"] if episode.exists() else "none"
            )
    finally:
        stop_load.set()
        server.kill()
        beside.join(timeout=60)
        server.wait(timeout=30)
    return trips, args.deploys, terminations


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="plain_room")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--deploys", type=int, default=10)
    parser.add_argument("--domain", type=int, default=200 + os.getpid() % 30)
    args = parser.parse_args()
    from traj_vln_mj.extras import missing_extra

    skip = missing_extra("g1")
    if skip is not None:
        print(f"skipped every twin figure: {skip}")
        return 0

    from unitree_sdk2py.core.channel import ChannelFactoryInitialize

    from traj_vln_mj.twin import DEFAULT_RATES_HZ

    work = Path(tempfile.mkdtemp(prefix="bench_twin_"))
    twin, ready = _start_twin(args, work / "twin")
    try:
        ChannelFactoryInitialize(args.domain, "lo")
        rates = _rates(args.seconds)
        for name, topic, key in TOPICS:
            print(f"{name}_configured: {DEFAULT_RATES_HZ[key.removesuffix('_hz')]:.1f}")
            print(f"{name}: {rates[topic]:.1f}")
        twin_ms, echo_ms = _round_trips()
        print(f"rpc_round_trip_ms: {twin_ms:.3f}")
        print(f"rpc_round_trip_ms_inprocess_echo: {echo_ms:.3f}")
        if args.deploys > 0:
            trips, runs, terminations = _deploy_trips(args, ready, work)
            print(f"false_watchdog_trips: {trips}")
            print(f"deploys: {runs}")
            print(f"deploy_terminations: {','.join(terminations)}")
        print(f"load_average_1min: {os.getloadavg()[0]:.2f}")
        return 0
    finally:
        twin.terminate()
        twin.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
