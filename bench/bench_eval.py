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
a shared machine makes the ratio meaningless; each setting's mean load is printed beside its
figures and ``speedup_2_vs_1_load_mean`` beside the ratio. ``--lp-threads 1 2`` also runs the
largest worker count with each value of Mesa's ``LP_NUM_THREADS`` per worker and prints each
against the default (``workers_2_lp2_over_default``; the default is ``cpu_count // workers``).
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


def run(jobs, planner: str, workers: int, lp_threads: int | None = None) -> dict[str, float]:
    """One evaluation from scratch; timing figures. ``lp_threads``: Mesa llvmpipe threads per
    worker (``LP_NUM_THREADS``; None: the workers' default, ``thread_env``)."""
    first: list[float] = []
    saved = os.environ.get("LP_NUM_THREADS")
    if lp_threads is not None:
        os.environ["LP_NUM_THREADS"] = str(lp_threads)  # thread_env leaves a set variable alone
    try:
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
    finally:
        if saved is None:
            os.environ.pop("LP_NUM_THREADS", None)
        else:
            os.environ["LP_NUM_THREADS"] = saved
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
    parser.add_argument(
        "--lp-threads",
        nargs="*",
        type=int,
        default=[],
        help="also run the largest worker count with each LP_NUM_THREADS value, e.g. 1 2",
    )
    args = parser.parse_args(argv)
    jobs = build_jobs(args.episodes, waypoints=parse_sweep(args.sweep) or (1,))
    print(f"jobs: {len(jobs)}")
    print(f"scenes: {len({j.scene for j in jobs})}")
    print(f"cpus: {os.cpu_count()}")
    print(f"mujoco_gl: {os.environ.get('MUJOCO_GL')}")
    settings = [(n, None) for n in args.workers]
    settings += [(max(args.workers), lp) for lp in args.lp_threads]
    results: dict[tuple[int, int | None], dict[str, float]] = {}
    loads: dict[tuple[int, int | None], list[float]] = {}
    for rep in range(max(1, args.repeats)):
        order = settings if rep % 2 == 0 else list(reversed(settings))
        for n, lp in order:
            name = f"workers_{n}" + (f"_lp{lp}" if lp is not None else "")
            load = os.getloadavg()[0]
            loads.setdefault((n, lp), []).append(load)
            print(f"run_{rep}_{name}_load_before: {load:.2f}")
            res = run(jobs, args.planner, n, lp)
            print(f"run_{rep}_{name}_wall_s: {res['wall_s']:.4g}")
            sys.stdout.flush()
            if (n, lp) not in results or res["wall_s"] < results[(n, lp)]["wall_s"]:
                results[(n, lp)] = res
    for (n, lp), res in results.items():
        name = f"workers_{n}" + (f"_lp{lp}" if lp is not None else "")
        for key, value in res.items():
            print(f"{name}_{key}: {value:.4g}")
        print(f"{name}_load_mean: {statistics.fmean(loads[(n, lp)]):.2f}")
    plain = {n: results[(n, None)] for n in args.workers}
    if 1 in plain and len(plain) > 1:
        top = max(plain)
        ratio = plain[top]["episodes_per_hour"] / plain[1]["episodes_per_hour"]
        mean_load = statistics.fmean(loads[(top, None)] + loads[(1, None)])
        print(f"speedup_{top}_vs_1: {ratio:.3f}")
        print(f"speedup_{top}_vs_1_load_mean: {mean_load:.2f}")
    top = max(args.workers)
    for lp in args.lp_threads:  # against the default (thread_env: cpus // workers threads each)
        ratio = results[(top, lp)]["episodes_per_hour"] / results[(top, None)]["episodes_per_hour"]
        print(f"workers_{top}_lp{lp}_over_default: {ratio:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
