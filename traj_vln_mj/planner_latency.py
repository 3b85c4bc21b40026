"""How long the planner takes, in the simulated loop's time (``--planner-latency``).

A :class:`PlannerLatency` gives the seconds one planner attempt takes: per call, stage (1 or 2)
and attempt (1, 2, ... with parse retries). Nothing sleeps: the episode loop advances the
simulation by that long while the call is pending (see :mod:`traj_vln_mj.episode`).

Forms of the option (:func:`parse_planner_latency`):

- ``0`` (the default): calls take no simulated time (the paper's evaluation protocol);
- a number of seconds, e.g. ``1.0``: every attempt of every stage takes that long;
- ``lognormal:MEDIAN:SIGMA``: a log-normal draw of median ``MEDIAN`` s and log-std ``SIGMA``,
  seeded from (episode seed, call, stage, attempt), so a rerun draws the same;
- ``measured``: each attempt's own wall-clock time (recorded, so a trace can replay it);
- ``trace:RUN_DIR`` or ``trace:PATH/episode.json``: the latencies an earlier run recorded (a
  ``deploy`` run's are the robot's real ones), looked up by (call, stage, attempt); a run that
  asks for an entry the trace does not have is refused (:class:`LatencyTraceError`, exit 2).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from traj_vln_mj.errors import ConfigError

#: The forms the option takes (for error messages).
FORMS = "0, SECONDS, lognormal:MEDIAN:SIGMA, measured, trace:RUN_DIR, trace:PATH/episode.json"


class LatencyKind(StrEnum):
    """Which form a :class:`PlannerLatency` is."""

    FIXED = "fixed"
    LOGNORMAL = "lognormal"
    MEASURED = "measured"
    TRACE = "trace"


class LatencyTraceError(ConfigError):
    """The trace has no latency for a (call, stage, attempt) the run asked for (exit 2)."""


#: (call index, stage 1 or 2, attempt from 1) -> seconds.
TraceKey = tuple[int, int, int]


@dataclass(frozen=True, kw_only=True)
class PlannerLatency:
    """Seconds one planner attempt takes in simulated time (see the module doc)."""

    kind: LatencyKind = LatencyKind.FIXED
    seconds: float = 0.0
    median_s: float = 0.0
    sigma: float = 0.0
    trace_path: str | None = None
    trace: dict[TraceKey, float] = field(default_factory=dict, repr=False, compare=False)

    @property
    def is_zero(self) -> bool:
        """True when every call takes no simulated time (today's protocol)."""
        return self.kind is LatencyKind.FIXED and self.seconds == 0.0

    def seconds_for(
        self, *, seed: int, call: int, stage: int, attempt: int, wall_s: float
    ) -> float:
        """The latency (s) of one attempt; ``wall_s``: its measured wall-clock time."""
        if self.kind is LatencyKind.FIXED:
            return self.seconds
        if self.kind is LatencyKind.MEASURED:
            return float(wall_s)
        if self.kind is LatencyKind.LOGNORMAL:
            rng = np.random.default_rng([seed & 0xFFFFFFFF, call, stage, attempt])
            return float(self.median_s * math.exp(self.sigma * rng.standard_normal()))
        key = (call, stage, attempt)
        if key not in self.trace:
            raise LatencyTraceError(
                f"the latency trace {self.trace_path} has no entry for call {call} stage {stage} "
                f"attempt {attempt} (it holds {len(self.trace)} entries over calls 0-"
                f"{max((k[0] for k in self.trace), default=-1)}); the run went past its end: "
                "replay it with the same planner and settings, or use a latency model"
            )
        return self.trace[key]

    def describe(self) -> str:
        """The option's text form (what the run saves)."""
        if self.kind is LatencyKind.FIXED:
            return f"{self.seconds:g}"
        if self.kind is LatencyKind.LOGNORMAL:
            return f"lognormal:{self.median_s:g}:{self.sigma:g}"
        if self.kind is LatencyKind.MEASURED:
            return "measured"
        return f"trace:{self.trace_path}"


def _finite_non_negative(text: str, what: str, option: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(
            f"planner latency {option!r}: {what} {text!r} is not a number; forms: {FORMS}"
        ) from None
    if not (math.isfinite(value) and value >= 0):
        raise ConfigError(
            f"planner latency {option!r}: {what} must be a finite number >= 0, got {text}"
        )
    return value


def parse_planner_latency(option: str | float | PlannerLatency) -> PlannerLatency:
    """A :class:`PlannerLatency` from the option's text; one-line :class:`ConfigError` naming
    the valid forms otherwise (a trace is read here, so a bad one fails before the run)."""
    if isinstance(option, PlannerLatency):
        return option
    if isinstance(option, int | float) and not isinstance(option, bool):
        option = repr(float(option))
    text = str(option).strip()
    if text == "measured":
        return PlannerLatency(kind=LatencyKind.MEASURED)
    if text.startswith("lognormal:"):
        parts = text.split(":")
        if len(parts) != 3:
            raise ConfigError(f"planner latency {text!r}: write lognormal:MEDIAN:SIGMA")
        median = _finite_non_negative(parts[1], "MEDIAN", text)
        sigma = _finite_non_negative(parts[2], "SIGMA", text)
        return PlannerLatency(kind=LatencyKind.LOGNORMAL, median_s=median, sigma=sigma)
    if text.startswith("trace:"):
        path = text[len("trace:") :]
        return PlannerLatency(kind=LatencyKind.TRACE, trace_path=path, trace=load_trace(path))
    return PlannerLatency(seconds=_finite_non_negative(text, "SECONDS", text))


def load_trace(path: str | Path) -> dict[TraceKey, float]:
    """The recorded latencies of a run folder or its ``episode.json``: (call, stage, attempt)
    -> seconds, from every call's ``latency`` entries."""
    p = Path(path)
    if p.is_dir():
        p = p / "episode.json"
    try:
        payload = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(
            f"latency trace {p} does not exist; give a run folder or its episode.json"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"latency trace {p} is not JSON: {exc}") from None
    calls = payload.get("calls") if isinstance(payload, dict) else None
    if not isinstance(calls, list):
        raise ConfigError(f"latency trace {p} has no calls list; is it a run's episode.json?")
    trace: dict[TraceKey, float] = {}
    for call in calls:
        for entry in (call or {}).get("latency") or []:
            try:
                key = (int(call["index"]), int(entry["stage"]), int(entry["attempt"]))
                trace[key] = float(entry["latency_s"])
            except (KeyError, TypeError, ValueError):
                raise ConfigError(
                    f"latency trace {p}: call {call.get('index')!r} has a malformed latency "
                    "entry (want stage, attempt, latency_s)"
                ) from None
    if not trace:
        raise ConfigError(
            f"latency trace {p} records no planner latencies (a run from before latencies "
            "were recorded?)"
        )
    return trace


__all__ = [
    "FORMS",
    "LatencyKind",
    "LatencyTraceError",
    "PlannerLatency",
    "load_trace",
    "parse_planner_latency",
]
