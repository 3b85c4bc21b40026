"""Batch-evaluation throughput: episodes per hour with 1 and with 2 local workers, and the ratio.

    python bench/bench_eval.py [--episodes plain_room apartment_1 ...] [--planner teacher]
                               [--workers 1 2] [--sweep 1]

Each setting runs the same job list from scratch into a fresh folder through
:func:`traj_vln_mj.eval.runner.evaluate` (worker start-up, scene loading and world building
included: what a user waits for). Prints ``name: value`` lines: per worker count the wall time,
episodes per hour, the time to the first finished episode (start-up), the mean episode time inside
a worker; then the speed-up of the largest worker count over 1. With ``--repeats R`` the worker
counts are run R times, alternating, and the fastest run of each is reported (other processes on
the machine only ever slow a run down); the 1-minute load average before each run is printed, as
a shared machine makes the ratio meaningless.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from traj_vln_mj.eval.jobs import build_jobs, parse_sweep  # noqa: E402
from traj_vln_mj.eval.runner import evaluate  # noqa: E402
from traj_vln_mj.eval.worker import WorkerSettings  # noqa: E402

DEFAULT_EPISODES = ("plain_room", "apartment_1", "apartment_2", "apartment_3")


def run(jobs, planner: str, workers: int) -> dict[str, float]:
    """One evaluation from scratch; timing figures."""
    first: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        t0 = time.perf_counter()
        outcome = evaluate(
            jobs,
            WorkerSettings(planner=planner),
            Path(tmp),
            workers=workers,
            progress=False,
            on_result=lambda r: first or first.append(time.perf_counter()),
        )
        wall = time.perf_counter() - t0
    ok = [r for r in outcome.records if r["status"] == "ok"]
    return {
        "episodes": float(outcome.ran),
        "failed": float(outcome.ran - len(ok)),
        "wall_s": wall,
        "episodes_per_hour": outcome.ran / wall * 3600.0,
        "first_result_s": (first[0] - t0) if first else float("nan"),
        "mean_episode_s": statistics.fmean(r["wall_s"] for r in outcome.records),
        "sr": statistics.fmean(r["metrics"]["sr"] for r in ok) if ok else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; prints ``name: value`` lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", nargs="+", default=list(DEFAULT_EPISODES))
    parser.add_argument("--planner", default="teacher")
    parser.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--sweep", default="1", help="waypoints per call values, e.g. 1,2")
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args(argv)
    jobs = build_jobs(args.episodes, waypoints=parse_sweep(args.sweep) or (1,))
    print(f"jobs: {len(jobs)}")
    print(f"scenes: {len({j.scene for j in jobs})}")
    print(f"cpus: {os.cpu_count()}")
    print(f"mujoco_gl: {os.environ.get('MUJOCO_GL')}")
    results: dict[int, dict[str, float]] = {}
    for rep in range(max(1, args.repeats)):
        order = args.workers if rep % 2 == 0 else list(reversed(args.workers))
        for n in order:
            print(f"run_{rep}_workers_{n}_load_before: {os.getloadavg()[0]:.2f}")
            res = run(jobs, args.planner, n)
            print(f"run_{rep}_workers_{n}_wall_s: {res['wall_s']:.4g}")
            sys.stdout.flush()
            if n not in results or res["wall_s"] < results[n]["wall_s"]:
                results[n] = res
    for n in args.workers:
        for key, value in results[n].items():
            print(f"workers_{n}_{key}: {value:.4g}")
    if 1 in results and len(results) > 1:
        top = max(results)
        ratio = results[top]["episodes_per_hour"] / results[1]["episodes_per_hour"]
        print(f"speedup_{top}_vs_1: {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
