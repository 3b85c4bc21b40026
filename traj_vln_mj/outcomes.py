"""How an episode ends, and the process exit codes every entry point derives from it.

One enumeration of terminations (:class:`Termination`) and one table of exit codes, shared by
``run``, ``eval`` and (on the real robot) ``deploy``, so that a CI script can tell the outcomes
apart. Values are the strings written to ``episode.json`` and ``metrics.json``.

===========  =======================================================  =========
termination  meaning                                                  ``run``
===========  =======================================================  =========
stop         the planner answered STOP                                0
(bad input)  a one-line error before the episode started              2
max_calls    the episode used ``max_calls`` planner calls             3
stuck        the robot moved less than ``stuck_distance`` over        4
             ``stuck_calls`` calls
parse_failure  an answer stayed malformed after the retries           5
planner_error  the planner raised (recorded with its type and text)   6
fell         the robot fell (a plant that can fall)                   7
robot_error  the link to the robot failed mid-episode (stale          1
             odometry, commands refused or unanswered); the robot is
             stopped and the record kept
stalled      the robot did not move while commanded to, 3 times       8
             (:mod:`traj_vln_mj.control.stall`); the robot was stopped
interrupted  a signal: Ctrl-C (SIGINT) or SIGTERM; the partial record   130 / 143
             is kept and ``episode.json`` names the signal
===========  =======================================================  =========

A signal always exits with ``128 + its number`` (:func:`signal_exit_code`: SIGINT 130, SIGTERM
143), also when it arrives while the run folder of a finished episode is written: that episode's
own termination is kept and ``episode.json``'s ``signal`` names what arrived (see
:mod:`traj_vln_mj.interrupts`).

``eval`` exits with :class:`EvalExit`: 0 all done, 1 some episodes crashed or failed, 2 bad input,
3 a ``--min-*`` / ``--max-*`` threshold not met, 130 interrupted (SIGINT), 143 terminated
(SIGTERM).
"""

from __future__ import annotations

from enum import IntEnum, StrEnum

#: Exit code of every entry point for bad input (a one-line error, nothing run).
BAD_INPUT_EXIT = 2
#: Exit code after Ctrl-C (128 + SIGINT), as shells report it.
INTERRUPTED_EXIT = 130
#: Exit code after SIGTERM (128 + 15).
TERMINATED_EXIT = 143


def signal_exit_code(signum: int) -> int:
    """The exit code of every entry point after signal ``signum``: 128 + its number."""
    return 128 + int(signum)


class Termination(StrEnum):
    """Why an episode ended (the value is what the run folder records)."""

    STOP = "stop"
    MAX_CALLS = "max_calls"
    STUCK = "stuck"
    PARSE_FAILURE = "parse_failure"
    PLANNER_ERROR = "planner_error"
    FELL = "fell"
    ROBOT_ERROR = "robot_error"
    STALLED = "stalled"
    INTERRUPTED = "interrupted"

    @property
    def exit_code(self) -> int:
        """The process exit code of ``run`` / ``deploy`` for this termination."""
        return RUN_EXIT_CODES[self]


#: ``run`` / ``deploy`` exit code per termination (bad input is :data:`BAD_INPUT_EXIT`).
RUN_EXIT_CODES: dict[Termination, int] = {
    Termination.STOP: 0,
    Termination.MAX_CALLS: 3,
    Termination.STUCK: 4,
    Termination.PARSE_FAILURE: 5,
    Termination.PLANNER_ERROR: 6,
    Termination.FELL: 7,
    Termination.ROBOT_ERROR: 1,
    Termination.STALLED: 8,
    Termination.INTERRUPTED: INTERRUPTED_EXIT,
}


class EvalExit(IntEnum):
    """Exit codes of ``python -m traj_vln_mj.eval``."""

    OK = 0
    EPISODES_FAILED = 1
    BAD_INPUT = BAD_INPUT_EXIT
    THRESHOLD_MISSED = 3
    INTERRUPTED = INTERRUPTED_EXIT
    TERMINATED = TERMINATED_EXIT


__all__ = [
    "BAD_INPUT_EXIT",
    "INTERRUPTED_EXIT",
    "RUN_EXIT_CODES",
    "TERMINATED_EXIT",
    "EvalExit",
    "Termination",
    "signal_exit_code",
]
