"""Load test of the planner server on loopback: many clients, a robot among them (tiny VLM, CPU).

    python bench/bench_serve.py [--clients 16] [--calls 20] [--gather-ms 5] [--max-batch 8]

1. The tiny random checkpoint (``traj_vln_mj.tiny``, the small-image card of the tests) loaded in
   process: stage-1 calls one at a time give the baseline calls/s.
2. The same card served by ``python -m traj_vln_mj.serve`` in a subprocess (its own interpreter,
   so the clients do not share its GIL). ``--clients`` threads, each with its own connection and
   a pre-encoded stage-1 body (distinct images per client), send ``--calls`` calls each, all
   starting together: calls/s, p50 and p99 latency, errors.
   Both use ``--torch-threads`` (1) torch threads.
3. One robot client (``X-TrajVLN-Role: robot``, a pause of ``--robot-pause-ms`` between calls,
   as a walking robot's) sends ``--calls`` calls while ``--clients - 1`` evaluation clients keep
   the server loaded: the robot's p99 latency, and the evaluation clients' p50 beside it.

Prints ``name: value`` lines: ``serve_clients16_calls_per_s``, ``serve_p50_ms``, ``serve_p99_ms``,
``serve_errors``, ``serve_robot_p99_ms``, ``serve_over_local_throughput`` (2's calls/s over 1's,
measured before and after the server ran),
``serve_mean_batch`` (calls per planner call, from ``/health``), ``local_calls_per_s``,
``serve_client1_calls_per_s`` (one client alone: the server's per-call overhead), the load
average before and after (the machine may be shared). ``tiny_batch8_over_sequential``: the
planner's own batch of 8 over 8 calls one at a time (median of 3 rounds), measured here when the
planner has the batch form (``stage1_batch``), else skipped with one line
(``bench/bench_planner.py`` measures the same figure at the paper's image sizes where it offers
it).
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
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from traj_vln_mj.planners import wire  # noqa: E402
from traj_vln_mj.planners.base import Stage1Request  # noqa: E402


def _requests(images, n: int) -> list[Stage1Request]:
    """``n`` stage-1 requests with distinct random images at the planner's sizes."""
    out = []
    for seed in range(n):
        rng = np.random.default_rng(seed)

        def img(size, rng=rng):
            w, h = images.rounded(size)
            return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)

        out.append(
            Stage1Request(
                instruction=f"walk to door {seed} and stop",
                history=tuple(img(images.history_size) for _ in range(images.history_count)),
                current=img(images.current_size),
            )
        )
    return out


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


def _local(planner, requests: list[Stage1Request], calls: int) -> float:
    """Calls/s of ``calls`` stage-1 calls one at a time, in process (after a warm-up)."""
    planner.stage1(requests[0])
    t0 = time.perf_counter()
    for i in range(calls):
        planner.stage1(requests[i % len(requests)])
    return calls / (time.perf_counter() - t0)


def _batch8(planner, requests: list[Stage1Request], rounds: int = 3) -> float | None:
    """The planner's batch of 8 over 8 calls one at a time, the median of ``rounds`` alternating
    rounds (None: no batch form)."""
    batch = getattr(planner, "stage1_batch", None)
    if not callable(batch):
        return None
    from traj_vln_mj.serve_queue import session_request

    eight = [requests[i % len(requests)] for i in range(8)]
    rows = [session_request(f"s{i}", r) for i, r in enumerate(eight)]
    batch(rows)  # warm-up
    ratios = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for r in eight:
            planner.stage1(r)
        one_at_a_time = time.perf_counter() - t0
        t0 = time.perf_counter()
        batch(rows)
        ratios.append(one_at_a_time / (time.perf_counter() - t0))
    return statistics.median(ratios)


class _Client(threading.Thread):
    """One client: its own connection, one pre-encoded body, ``calls`` calls (or until ``stop``
    is set, at most ``calls``), latencies in seconds."""

    def __init__(self, url, body, calls, start, *, robot=False, pause_s=0.0, stop=None):
        super().__init__(daemon=True)
        self.url, self.body, self.calls, self.start_ = url, body, calls, start
        self.headers = {"content-type": "application/json"}
        if robot:
            self.headers[wire.ROLE_HEADER] = "robot"
        self.pause_s, self.stop = pause_s, stop
        self.latencies: list[float] = []
        self.errors: list[str] = []

    def run(self) -> None:
        import httpx

        with httpx.Client(base_url=self.url, timeout=300) as client:
            self.start_.wait()
            for _ in range(self.calls):
                if self.stop is not None and self.stop.is_set():
                    break
                t0 = time.perf_counter()
                try:
                    r = client.post("/stage1", content=self.body, headers=self.headers)
                    ok = r.status_code == 200
                    if not ok:
                        self.errors.append(f"{r.status_code} {r.text[:100]}")
                except httpx.HTTPError as exc:
                    ok = False
                    self.errors.append(f"{type(exc).__name__}: {exc}")
                if ok:
                    self.latencies.append(time.perf_counter() - t0)
                if self.pause_s:
                    time.sleep(self.pause_s)


def _run(clients: list[_Client], start: threading.Event) -> float:
    for c in clients:
        c.start()
    time.sleep(0.2)  # every client connected and waiting (not a measurement)
    t0 = time.perf_counter()
    start.set()
    for c in clients:
        c.join()
    return time.perf_counter() - t0


def _serve(card: Path, args) -> tuple[subprocess.Popen, str, Path]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = Path(tempfile.mkdtemp()) / "server.log"
    cmd = [
        sys.executable, "-m", "traj_vln_mj.serve", "--planner", str(card), "--port", str(port),
        "--max-queued", str(4 * args.clients), "--max-batch", str(args.max_batch),
        "--gather-ms", str(args.gather_ms), "--option", "device=cpu",
    ]  # fmt: skip
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=out)
    url = f"http://127.0.0.1:{port}"
    import httpx

    for _ in range(600):  # bounded: at most ~2 min to load
        if proc.poll() is not None:
            raise SystemExit(f"the server exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(url + "/health", timeout=1).status_code == 200:
                return proc, url, log
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.terminate()
    raise SystemExit(f"the server did not start: {log.read_text()[-2000:]}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--calls", type=int, default=20, help="calls per client")
    parser.add_argument("--gather-ms", type=float, default=5.0)
    parser.add_argument("--max-batch", type=int, default=8)
    parser.add_argument("--robot-pause-ms", type=float, default=50.0)
    parser.add_argument("--local-calls", type=int, default=40)
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads of the in-process planner and of the server (1: on a shared machine "
        "2 threads of a tiny model mostly wait for each other)",
    )
    args = parser.parse_args(argv)
    if args.clients < 2 or args.calls < 1 or args.torch_threads < 1:
        parser.error("--clients must be >= 2, --calls and --torch-threads >= 1")
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(args.torch_threads)

    import httpx

    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.tiny import write_tiny_card, write_tiny_checkpoint

    print(f"load_average_1m_before: {os.getloadavg()[0]:.2f}")
    print(f"torch_threads: {args.torch_threads}")
    tmp = Path(tempfile.mkdtemp())
    card = write_tiny_card(tmp / "tiny.toml", write_tiny_checkpoint(tmp / "ckpt", "qwen3vl"))
    import torch

    torch.set_num_threads(args.torch_threads)  # the server: OMP_NUM_THREADS, inherited
    planner = make_planner(str(card), device="cpu")
    requests = _requests(planner.images, args.clients)
    local_before = _local(planner, requests, args.local_calls)
    batch8 = _batch8(planner, requests)
    bodies = [json.dumps(wire.stage1_body(r).model_dump()).encode() for r in requests]

    proc, url, log = _serve(card, args)
    try:
        httpx.post(url + "/stage1", content=bodies[0], headers={"content-type": "application/json"})
        start = threading.Event()
        alone = _Client(url, bodies[0], args.calls, start)  # one client: the per-call overhead
        wall_alone = _run([alone], start)
        one_client = len(alone.latencies) / wall_alone
        start = threading.Event()
        clients = [_Client(url, bodies[i], args.calls, start) for i in range(args.clients)]
        wall = _run(clients, start)
        latencies = [x for c in clients for x in c.latencies]
        errors = [e for c in clients for e in c.errors]
        health = httpx.get(url + "/health").json()["queue"]

        start, stop = threading.Event(), threading.Event()
        robot = _Client(url, bodies[0], args.calls, start, robot=True)
        robot.pause_s = args.robot_pause_ms / 1e3
        evals = [
            _Client(url, bodies[i], 50 * args.calls, start, stop=stop)
            for i in range(1, args.clients)
        ]
        for c in [robot, *evals]:
            c.start()
        time.sleep(0.2)
        start.set()
        robot.join()
        stop.set()
        for c in evals:
            c.join()
        errors += robot.errors + [e for c in evals for e in c.errors]
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    local_after = _local(planner, requests, args.local_calls)  # the load moves: before and after
    planner.close()
    local = (local_before + local_after) / 2

    n = args.clients
    calls_per_s = len(latencies) / wall
    print(f"local_calls_per_s: {local:.1f}")
    print(f"local_calls_per_s_before_after: {local_before:.1f} {local_after:.1f}")
    print(f"serve_client1_calls_per_s: {one_client:.1f}")
    print(f"serve_clients{n}_calls_per_s: {calls_per_s:.1f}")
    print(f"serve_p50_ms: {_percentile(latencies, 50) * 1e3:.0f}")
    print(f"serve_p99_ms: {_percentile(latencies, 99) * 1e3:.0f}")
    print(f"serve_max_ms: {max(latencies) * 1e3:.0f}")
    print(f"serve_errors: {len(errors)}")
    print(f"serve_mean_batch: {health['calls'] / max(1, health['batches']):.2f}")
    print(f"serve_robot_p99_ms: {_percentile(robot.latencies, 99) * 1e3:.0f}")
    print(f"serve_robot_p50_ms: {_percentile(robot.latencies, 50) * 1e3:.0f}")
    eval_latencies = [x for c in evals for x in c.latencies]
    print(f"serve_eval_p50_ms_beside_robot: {_percentile(eval_latencies, 50) * 1e3:.0f}")
    print(f"serve_over_local_throughput: {calls_per_s / local:.2f}")
    if batch8 is None:
        print("tiny_batch8_over_sequential: skipped (the planner has no batch form, stage1_batch)")
    else:
        print(f"tiny_batch8_over_sequential: {batch8:.2f}")
    print(f"load_average_1m_after: {os.getloadavg()[0]:.2f}")
    for e in errors[:5]:
        print(f"error: {e}", file=sys.stderr)
    print(f"server log: {log}", file=sys.stderr)
    return 0 if not errors else 1


if __name__ == "__main__":
    sys.exit(main())
