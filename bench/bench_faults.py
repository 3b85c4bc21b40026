"""Time the whole fault suite: one controller, the response plant, this machine.

    python bench/bench_faults.py [--controller follower] [--plant response]
                                 [--episodes-per-scenario 1] [--workers 2]
                                 [--baseline-workers 1] [--out DIR]

Runs ``python -m traj_vln_mj.faults`` over every scenario into a fresh folder (``--out``: kept;
default a temporary one) and prints ``name: value`` lines: ``faults_suite_s`` (wall seconds of
the whole suite with ``--workers`` scenarios at once), ``faults_workers``, ``faults_scenarios``,
``faults_passed`` / ``faults_failed`` / ``faults_skipped`` (scenario counts), ``faults_exit``
(the suite's exit code) and the target (``faults_suite_s`` under 600 s, so a team can run the
suite in CI). ``--baseline-workers N`` first times the same suite with N workers in this run
(``faults_suite_baseline_s``, ``faults_speedup``): compare only figures of one run, the machine's
load changes between runs. Exit 0 whatever the figures (a bench reports, it gates nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from traj_vln_mj.faults.__main__ import main as faults_main  # noqa: E402

#: The target of the whole suite's wall time (s).
TARGET_S = 600.0


def _timed_suite(args: argparse.Namespace, workers: int, out: Path) -> tuple[float, int, dict]:
    """Wall seconds, exit code and ``faults.json`` of one suite run into ``out``."""
    t0 = time.perf_counter()
    code = faults_main(
        [
            "--controller",
            args.controller,
            "--plant",
            args.plant,
            "--episodes-per-scenario",
            str(args.episodes_per_scenario),
            "--workers",
            str(workers),
            "--out",
            str(out),
        ]
    )
    wall = time.perf_counter() - t0
    path = out / "faults.json"
    return wall, code, json.loads(path.read_text()) if path.is_file() else {}


def main(argv: list[str] | None = None) -> int:
    """Run and time the suite; print the figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--controller", default="follower")
    ap.add_argument("--plant", default="response")
    ap.add_argument("--episodes-per-scenario", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--baseline-workers", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_faults_") as tmp:
        out = args.out or Path(tmp) / "faults"
        if args.baseline_workers is not None:
            base_out = out.with_name(out.name + "-base")
            base, _, _ = _timed_suite(args, args.baseline_workers, base_out)
        wall, code, report = _timed_suite(args, args.workers, out)
    rows = report.get("scenarios", [])
    print(f"faults_suite_s: {wall:.1f}")
    print(f"faults_workers: {args.workers}")
    if args.baseline_workers is not None:
        print(f"faults_suite_baseline_s: {base:.1f}")
        print(f"faults_baseline_workers: {args.baseline_workers}")
        print(f"faults_speedup: {base / wall:.2f}")
    print(f"faults_scenarios: {len(rows)}")
    print(f"faults_passed: {sum(1 for r in rows if r['passed'] is True)}")
    print(f"faults_failed: {sum(1 for r in rows if r['passed'] is False)}")
    print(f"faults_skipped: {sum(1 for r in rows if r['passed'] is None)}")
    print(f"faults_exit: {code}")
    verdict = "ok" if wall < TARGET_S else "MISSED"
    print(f"# target faults_suite_s < {TARGET_S:g}: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
