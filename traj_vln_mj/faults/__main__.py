"""``python -m traj_vln_mj.faults``: does a controller survive the real G1? (docs/controllers.md)

Runs the named scenarios (:mod:`traj_vln_mj.faults.scenarios`) with the teacher planner and the
chosen controller, prints a table, writes ``OUT/faults.json``, ``faults.md`` and ``faults.png``.
Exit codes: 0 every scenario passed (skipped ones do not count), 3 one failed, 2 bad input (a
one-line error, nothing run), 130 / 143 interrupted by SIGINT / SIGTERM (rerun with the same
``--out`` to resume: finished episodes are kept).
"""

from __future__ import annotations

import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from traj_vln_mj.control.locomotion import require_policy
from traj_vln_mj.control.registry import ControllerSpec, resolved
from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.faults.report import format_table, header_of, suite_passed, write_outputs
from traj_vln_mj.faults.scenarios import select
from traj_vln_mj.faults.suite import SuiteSettings, run_suite
from traj_vln_mj.interrupts import exit_with, received, signal_flags, signal_name
from traj_vln_mj.outcomes import BAD_INPUT_EXIT, signal_exit_code

#: Exit code when a scenario failed.
FAILED_EXIT = 3


@dataclass(kw_only=True)
class FaultArgs:
    """Run the fault suite: the teacher planner and your controller under the G1's faults."""

    controller: str = "follower"
    """A registered controller (follower, pure-pursuit, mpc) or module:Class."""
    controller_config: Path | None = None
    """TOML with the controller's settings (unknown keys are refused) and an optional [profile]."""
    plant: Literal["response", "physics", "kinematic"] = "response"
    """What realises the twists (the scenarios change the response / physics plant's robot)."""
    scenarios: str | None = None
    """Comma-separated scenario names (default: all, in order)."""
    episodes_per_scenario: int = 1
    """Episodes per scenario: 1, 2 or 3 (CI: 1)."""
    out: Path = Path("faults")
    """Output folder: faults.json, faults.md, faults.png, scenarios/NAME (eval folders)."""
    seed: int = 0
    """Run seed (each episode's seed derives from it)."""
    workers: int = 1
    """Scenarios run at once, each in its own worker process (the results do not depend on it)."""


def execute(args: FaultArgs) -> int:
    """Run the suite the arguments describe; the exit code."""
    spec = ControllerSpec(name=args.controller, config=args.controller_config)
    controller = resolved(spec)  # a bad controller or config is bad input before anything runs
    chosen = select(args.scenarios)
    suite = SuiteSettings(
        controller=spec,
        plant=args.plant,
        episodes_per_scenario=args.episodes_per_scenario,
        out=args.out,
        seed=args.seed,
        workers=args.workers,
    )
    if args.plant == "physics":  # a missing policy package is bad input, before anything runs
        require_policy()
    try:
        results = run_suite(chosen, suite)
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", None) or received() or signal.SIGINT
        print(f"interrupted ({signal_name(signum)}); rerun to resume", file=sys.stderr)
        return signal_exit_code(signum)
    paths = write_outputs(results, header_of(suite, controller), args.out)
    print(format_table(results))
    print(f"wrote {paths['json']}, {paths['md']}, {paths['png']}", file=sys.stderr)
    return 0 if suite_passed(results) else FAILED_EXIT


def main(argv: list[str] | None = None) -> int:
    """Entry point; the process exit code."""
    with signal_flags():
        try:
            args = tyro.cli(
                FaultArgs,
                args=list(sys.argv[1:] if argv is None else argv),
                prog="python -m traj_vln_mj.faults",
            )
            code: int | None = execute(args)
        except TrajVlnError as exc:
            if received() is None:
                print(f"error: {exc}", file=sys.stderr)
                return BAD_INPUT_EXIT
            code = None
        except KeyboardInterrupt:
            code = None
        signum = received()
        if signum is None:
            return int(code if code is not None else signal_exit_code(signal.SIGINT))
        return signal_exit_code(signum)


if __name__ == "__main__":
    exit_with(main)
