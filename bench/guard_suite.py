"""The guard-off and profile-sweep suite: the teacher over the shipped episodes with no
simulation-only safety net, and under drawn response profiles.

    python bench/guard_suite.py [--episodes plain_room apartment_1 ...] [--max-episodes K]
                                [--profiles 8] [--skip-physics] [--skip-baseline] [--out DIR]

Runs through ``python -m traj_vln_mj.eval`` (each into its own folder under ``--out``, so a rerun
resumes): the response plant with ``--guard on`` (the baseline, today's behaviour) and with
``--guard off``; the physics plant with ``--guard off`` (unless ``--skip-physics``); the response
plant with ``--profile-sweep N``. Prints ``name: value`` lines (SR as fractions, counts per run)
and each target with ``ok`` / ``MISSED``: SR >= 0.9 on the response plant with the guard off,
SR >= 0.8 with 0 falls on the physics plant, worst-profile SR >= 0.8. ``--max-episodes K`` runs
the first K episodes only (CI). Exit code 0 whatever the figures (a bench reports; it gates
nothing), 1 when an evaluation failed to run.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import tempfile
from contextlib import redirect_stdout
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from traj_vln_mj.eval.__main__ import main as eval_main  # noqa: E402
from traj_vln_mj.eval.profile_sweep import worst_profile  # noqa: E402
from traj_vln_mj.eval.results import read_results  # noqa: E402

DEFAULT_EPISODES = ("plain_room", "apartment_1", "apartment_2", "apartment_3")
#: (figure, bound, at least?) targets of the suite.
TARGETS = (
    ("response_guard_off_sr", 0.9, True),
    ("physics_guard_off_sr", 0.8, True),
    ("physics_guard_off_falls", 0, False),
    ("sweep_worst_profile_sr", 0.8, True),
)


def evaluate(name: str, out: Path, episodes, extra: list[str], limit: int | None) -> list[dict]:
    """One eval run into ``out / name`` (resumes); its records. The eval's table is printed."""
    argv = [*episodes, "--out", str(out / name), "--no-progress", *extra]
    if limit is not None:
        argv += ["--limit", str(limit)]
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = eval_main(argv)
    print(f"# {name}: eval {' '.join(argv)} -> exit {code}")
    print("\n".join("# " + line for line in buf.getvalue().splitlines()))
    if code not in (0, 1):
        raise SystemExit(f"eval {name} exited {code}")
    return read_results(out / name)


def figures(prefix: str, records: list[dict]) -> dict[str, float]:
    """SR (failed runs count 0), falls, contacts and collisions of one run's records."""
    srs = [float((r.get("metrics") or {}).get("sr") or 0.0) for r in records]
    return {
        f"{prefix}_episodes": len(records),
        f"{prefix}_sr": statistics.fmean(srs) if srs else float("nan"),
        f"{prefix}_falls": sum(int(r.get("falls") or 0) for r in records),
        f"{prefix}_contacts": sum(int(r.get("contacts") or 0) for r in records),
        f"{prefix}_collisions": sum(
            int((r.get("metrics") or {}).get("collisions") or 0) for r in records
        ),
        f"{prefix}_failed": sum(r.get("status") != "ok" for r in records),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", nargs="+", default=list(DEFAULT_EPISODES))
    parser.add_argument("--max-episodes", type=int, default=None)
    parser.add_argument("--profiles", type=int, default=8)
    parser.add_argument("--skip-physics", action="store_true")
    parser.add_argument(
        "--skip-baseline", action="store_true", help="no response run with the guard on"
    )
    parser.add_argument("--out", type=Path, default=None, help="results folders (default: temp)")
    args = parser.parse_args(argv)
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="guard_suite_")
        args.out = Path(tmp.name)
    k, n = args.max_episodes, args.profiles
    out: dict[str, float] = {}
    try:
        runs = [] if args.skip_baseline else [("response_guard_on", ["--plant", "response"], k)]
        runs.append(("response_guard_off", ["--plant", "response", "--guard", "off"], k))
        if not args.skip_physics:
            runs.append(("physics_guard_off", ["--plant", "physics", "--guard", "off"], k))
        for name, extra, limit in runs:
            out.update(figures(name, evaluate(name, args.out, args.episodes, extra, limit)))
        sweep_extra = ["--plant", "response", "--profile-sweep", str(n)]
        limit = None if k is None else k * n
        sweep = evaluate("sweep", args.out, args.episodes, sweep_extra, limit)
        worst = worst_profile(sweep)
        out["sweep_profiles"] = n
        out["sweep_runs"] = len(sweep)
        out["sweep_worst_profile_sr"] = worst.sr if worst is not None else float("nan")
        out["sweep_worst_profile"] = worst.profile if worst is not None else -1
        out["sweep_mean_sr"] = statistics.fmean(
            float((r.get("metrics") or {}).get("sr") or 0.0) for r in sweep
        )
    finally:
        if tmp is not None:
            tmp.cleanup()
    for name, value in out.items():
        print(f"{name}: {value:.3f}" if isinstance(value, float) else f"{name}: {value}")
    for name, bound, at_least in TARGETS:
        if name not in out:
            continue
        met = out[name] >= bound if at_least else out[name] <= bound
        print(f"target {name} {'>=' if at_least else '<='} {bound}: {'ok' if met else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
