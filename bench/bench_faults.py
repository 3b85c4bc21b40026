"""Time the whole fault suite: one controller, the response plant, this machine.

    python bench/bench_faults.py [--controller follower] [--plant response]
                                 [--episodes-per-scenario 1] [--out DIR]

Runs ``python -m traj_vln_mj.faults`` over every scenario into a fresh folder (``--out``: kept;
default a temporary one) and prints ``name: value`` lines: ``faults_suite_s`` (wall seconds of
the whole suite), ``faults_scenarios``, ``faults_passed`` / ``faults_failed`` /
``faults_skipped`` (scenario counts), ``faults_exit`` (the suite's exit code) and the target
(``faults_suite_s`` under 600 s, so a team can run the suite in CI). Exit 0 whatever the figures
(a bench reports, it gates nothing).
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


def main(argv: list[str] | None = None) -> int:
    """Run and time the suite; print the figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--controller", default="follower")
    ap.add_argument("--plant", default="response")
    ap.add_argument("--episodes-per-scenario", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_faults_") as tmp:
        out = args.out or Path(tmp) / "faults"
        t0 = time.perf_counter()
        code = faults_main(
            [
                "--controller",
                args.controller,
                "--plant",
                args.plant,
                "--episodes-per-scenario",
                str(args.episodes_per_scenario),
                "--out",
                str(out),
            ]
        )
        wall = time.perf_counter() - t0
        report = (
            json.loads((out / "faults.json").read_text()) if (out / "faults.json").is_file() else {}
        )
    rows = report.get("scenarios", [])
    print(f"faults_suite_s: {wall:.1f}")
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
