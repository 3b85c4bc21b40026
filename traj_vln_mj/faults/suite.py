"""Run the fault suite: every scenario through eval's runner, judged against its thresholds.

Each scenario is one :func:`~traj_vln_mj.eval.runner.evaluate` call (one worker process, the
teacher planner) into ``OUT/scenarios/NAME`` (``blocked``: one per episode, its box placed on
that episode's reference path), with the scenario's episode settings, simulated profile, believed
mounts and guard; the run folders it saves give each episode's settled turns and stalls. A rerun
with the same ``--out`` resumes (finished episodes are skipped; a folder holds one controller and
plant's results: eval's run identity refuses another). ``SuiteSettings.workers`` scenarios run at
once (a thread each driving its own worker process; the CPUs shared out as eval's ``--workers``
shares them): the scenarios are independent, so the results do not depend on it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.control.registry import ControllerSpec, resolved
from traj_vln_mj.episode import EpisodeConfig, PlanningMode
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.jobs import Job, build_jobs
from traj_vln_mj.eval.pool import environment
from traj_vln_mj.eval.runner import evaluate
from traj_vln_mj.eval.worker import WorkerSettings, thread_env
from traj_vln_mj.faults.conditions import Box
from traj_vln_mj.faults.scenarios import (
    EPISODES,
    FAULT_EPISODES_PATH,
    Scenario,
    Thresholds,
    believed_mounts,
)

Plant = Literal["response", "physics", "kinematic"]


@dataclass(frozen=True, kw_only=True)
class SuiteSettings:
    """What the whole suite runs with (the command line's)."""

    controller: ControllerSpec = dataclasses.field(default_factory=ControllerSpec)
    plant: Plant = "response"
    episodes_per_scenario: int = 1
    out: Path = Path("faults")
    seed: int = 0
    #: Scenarios run at once (each in its own worker process).
    workers: int = 1

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")


@dataclass(frozen=True, kw_only=True)
class ScenarioResult:
    """One scenario's row of ``faults.json`` (``passed`` None: skipped, ``reason`` says why)."""

    name: str
    episodes: int
    sr: float | None
    ne_m: float | None
    turn_error_deg_max: float | None
    waypoint_error_m_mean: float | None
    tracking_error_m_mean: float | None
    stalls: int
    falls: int
    passed: bool | None
    thresholds: dict[str, Any]
    misses: tuple[str, ...] = ()
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``misses``: which thresholds failed, ``reason``: why skipped)."""
        return dataclasses.asdict(self) | {"misses": list(self.misses)}


def _episode_sources(scenario: Scenario, count: int) -> list[tuple[str, str]]:
    if not 1 <= count <= 3:
        raise ConfigError(f"--episodes-per-scenario must be 1, 2 or 3, got {count}")
    return list(EPISODES[scenario.episodes][:count])


def scenario_jobs(scenario: Scenario, count: int, seed: int) -> list[Job]:
    """The scenario's first ``count`` episodes as eval jobs (``waypoints_per_call`` each)."""
    wanted = _episode_sources(scenario, count)
    sources = sorted({str(FAULT_EPISODES_PATH) if s == "faults" else s for s, _ in wanted})
    ids = {e for _, e in wanted}
    waypoints = (scenario.waypoints_per_call,)
    jobs = [j for j in build_jobs(sources, waypoints=waypoints, seed=seed) if j.episode_id in ids]
    order = [e for _, e in wanted]
    return sorted(jobs, key=lambda j: order.index(j.episode_id))


def episode_config(scenario: Scenario, controller: ControllerSpec) -> EpisodeConfig:
    """The scenario's episode settings, with the controller where the loop takes one."""
    return EpisodeConfig(
        planner_latency=scenario.planner_latency,
        planning=PlanningMode(scenario.planning),
        controller=controller,
    )


def box_on_path(job: Job, scenario: Scenario) -> Box:
    """The scenario's unmapped box, centred on the job's reference path at ``box_at`` of its
    length (world m)."""
    path = np.asarray(job.episode.reference_path, dtype=np.float64)[:, :2]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    s = float(scenario.box_at or 0.0) * float(cum[-1])
    x = float(np.interp(s, cum, path[:, 0]))
    y = float(np.interp(s, cum, path[:, 1]))
    return (x, y, *scenario.box_half)


def _settings(
    scenario: Scenario, suite: SuiteSettings, out: Path, boxes: tuple[Box, ...]
) -> WorkerSettings:
    mounts = believed_mounts(scenario.mount_error) if scenario.mount_error else None
    return WorkerSettings(
        planner="teacher",
        episode=episode_config(scenario, suite.controller),
        plant=PlantKind(suite.plant),
        guard=Guard(scenario.guard),
        runs_dir=str(out / "runs"),
        believed_mounts=mounts,
        response_profile=scenario.simulated_profile(),
        unmapped_boxes=boxes,
    )


def _identity(scenario: Scenario, suite: SuiteSettings) -> dict[str, Any]:
    return {
        "planner": "teacher",
        "scenario": scenario.name,
        "plant": suite.plant,
        "seed": suite.seed,
        "controller": resolved(suite.controller),
    }


def run_scenario(scenario: Scenario, suite: SuiteSettings) -> ScenarioResult:
    """Run one scenario (see the module doc) and judge it."""
    if suite.plant not in scenario.plants:
        return _skipped(scenario, f"not on the {suite.plant} plant")
    jobs = scenario_jobs(scenario, suite.episodes_per_scenario, suite.seed)
    folder = suite.out / "scenarios" / scenario.name
    groups: list[tuple[Path, list[Job], tuple[Box, ...]]]
    if scenario.box_at is not None:
        groups = [
            (folder / f"{j.scene}-{j.episode_id}", [j], (box_on_path(j, scenario),)) for j in jobs
        ]
    else:
        groups = [(folder, jobs, ())]
    records: list[dict[str, Any]] = []
    for out, group, boxes in groups:
        outcome = evaluate(
            group,
            _settings(scenario, suite, out, boxes),
            out,
            workers=1,
            identity=_identity(scenario, suite),
            progress=False,
        )
        records.extend({**r, "unmapped_boxes": [list(b) for b in boxes]} for r in outcome.records)
    return judge(scenario, records)


def _skipped(scenario: Scenario, reason: str) -> ScenarioResult:
    return ScenarioResult(
        name=scenario.name,
        episodes=0,
        sr=None,
        ne_m=None,
        turn_error_deg_max=None,
        waypoint_error_m_mean=None,
        tracking_error_m_mean=None,
        stalls=0,
        falls=0,
        passed=None,
        thresholds=scenario.thresholds.as_dict(),
        reason=reason,
    )


class EpisodeFacts(NamedTuple):
    """What a result's run folder adds: the settled turns, the stalls, the contact onsets away
    from the episode's unmapped boxes and the plans' tracking errors (m, see
    :func:`tracking_errors`)."""

    turns: list[dict[str, float]]
    stalls: int
    contacts_elsewhere: int
    tracking: list[float]


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    length = float(ab @ ab)
    u = 0.0 if length < 1e-12 else float(np.clip((p - a) @ ab / length, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))


def tracking_errors(calls: list[dict[str, Any]], odometry: np.ndarray) -> list[float]:
    """Per executed plan: the largest distance (m, odometry frame) of the robot's odometry
    position, from the plan's execution start to the next plan's, from the plan's polyline (the
    odometry position at its capture, then its ``waypoints_world``). A controller that follows
    the plan it was given stays on it; one that re-places the waypoints from where the robot is
    later (or cuts across) does not. ``odometry``: rows (t, x, y, yaw)."""
    starts = [c.get("execution_start_s") for c in calls]
    out = []
    for i, call in enumerate(calls):
        points, t0 = call.get("waypoints_world"), call.get("execution_start_s")
        captured = call.get("down_capture_time_s")
        if not points or t0 is None or captured is None or not len(odometry):
            continue
        t1 = next((s for s in starts[i + 1 :] if s is not None), odometry[-1, 0])
        k = min(int(np.searchsorted(odometry[:, 0], captured)), len(odometry) - 1)
        poly = np.vstack([odometry[k, 1:3], np.asarray(points, dtype=np.float64)[:, :2]])
        rows = odometry[(odometry[:, 0] >= t0) & (odometry[:, 0] <= t1)][:, 1:3]
        if len(rows):
            out.append(
                max(
                    min(_segment_distance(p, poly[j], poly[j + 1]) for j in range(len(poly) - 1))
                    for p in rows
                )
            )
    return out


#: A contact within this distance (m) of an unmapped box's edge counts as the box's.
BOX_CONTACT_MARGIN_M = 0.5


def _episode_facts(record: dict[str, Any]) -> EpisodeFacts:
    run_dir = record.get("run_dir")
    if not run_dir or not (Path(run_dir) / "episode.json").is_file():
        return EpisodeFacts([], 0, int(record.get("contacts") or 0), [])
    data = json.loads((Path(run_dir) / "episode.json").read_text(encoding="utf-8"))
    calls = data.get("calls") or []
    turns = [c["turn"] for c in calls if c.get("turn")]
    stalls = sum(1 for c in calls if "stalled" in str(c.get("executed") or ""))
    table = data.get("poses") or {}
    poses = np.asarray(table.get("values") or [], dtype=np.float64).reshape(-1, 4)  # t, x, y, yaw
    elsewhere = 0
    for t in data.get("contact_times") or []:
        k = int(np.clip(np.searchsorted(poses[:, 0], float(t)), 0, max(0, len(poses) - 1)))
        xy = poses[k, 1:3] if len(poses) else np.zeros(2)
        near = any(
            abs(xy[0] - x) <= hx + BOX_CONTACT_MARGIN_M
            and abs(xy[1] - y) <= hy + BOX_CONTACT_MARGIN_M
            for x, y, hx, hy in record.get("unmapped_boxes") or []
        )
        elsewhere += 0 if near else 1
    odo = data.get("odometry") or {}
    odometry = np.asarray(odo.get("values") or [], dtype=np.float64).reshape(-1, 4)
    return EpisodeFacts(turns, stalls, elsewhere, tracking_errors(calls, odometry))


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(kept)) if kept else None


def judge(scenario: Scenario, records: list[dict[str, Any]]) -> ScenarioResult:
    """The scenario's measures over its episodes' results and whether its thresholds hold."""
    th = scenario.thresholds
    metrics = [r.get("metrics") or {} for r in records]
    facts = [_episode_facts(r) for r in records]
    turns = [t for f in facts for t in f.turns]
    stalls = sum(f.stalls for f in facts)
    falls = sum(int(r.get("falls") or 0) for r in records)
    sr = _mean([float(m.get("sr", 0.0)) for m in metrics]) if records else None
    ne = _mean([m["ne"] for m in metrics if m.get("ne") is not None])
    wp = _mean([(m.get("waypoint_error_m") or {}).get("mean") for m in metrics])
    turn_max = max((float(t["error_deg"]) for t in turns), default=None)
    tracking = _mean([e for f in facts for e in f.tracking])
    elsewhere = max((f.contacts_elsewhere for f in facts), default=0)
    collisions = sum(int(m.get("collisions") or 0) for m in metrics)
    misses = _misses(th, records, turns, sr, ne, wp, stalls, falls, elsewhere)
    bound = th.max_tracking_error_m
    if bound is not None and tracking is not None and tracking > bound:
        misses.append(f"tracking_error_m_mean {tracking:.3f} (max {bound})")
    if th.max_collisions is not None and collisions > th.max_collisions:
        misses.append(f"collisions {collisions} (max {th.max_collisions})")
    return ScenarioResult(
        name=scenario.name,
        episodes=len(records),
        sr=sr,
        ne_m=ne,
        turn_error_deg_max=turn_max,
        waypoint_error_m_mean=wp,
        tracking_error_m_mean=tracking,
        stalls=stalls,
        falls=falls,
        passed=not misses,
        thresholds=th.as_dict(),
        misses=tuple(misses),
    )


def _misses(
    th: Thresholds,
    records: list[dict[str, Any]],
    turns: list[dict[str, float]],
    sr: float | None,
    ne: float | None,
    wp: float | None,
    stalls: int,
    falls: int,
    contacts_elsewhere: int,
) -> list[str]:
    """Which thresholds failed, each as ``name value (bound)``."""
    out = []
    failed = [r["key"] for r in records if r.get("status") != "ok"]
    if failed or not records:
        out.append(f"episodes failed: {', '.join(failed) or 'none ran'}")
    if th.min_sr is not None and (sr is None or sr < th.min_sr - 1e-9):
        out.append(f"sr {sr} (min {th.min_sr})")
    if th.max_ne_m is not None and (ne is None or ne > th.max_ne_m):
        out.append(f"ne_m {ne} (max {th.max_ne_m})")
    if th.turn_abs_deg is not None:
        for t in turns:
            bound = max(th.turn_abs_deg, th.turn_rel * abs(float(t["commanded_deg"])))
            if float(t["error_deg"]) > bound:
                out.append(
                    f"turn of {t['commanded_deg']:.0f} deg settled {t['error_deg']:.2f} deg off"
                    f" (max {bound:.2f})"
                )
                break
    if th.max_waypoint_error_m is not None and wp is not None and wp > th.max_waypoint_error_m:
        out.append(f"waypoint_error_m_mean {wp:.3f} (max {th.max_waypoint_error_m})")
    if falls > th.max_falls:
        out.append(f"falls {falls} (max {th.max_falls})")
    if th.max_stalls is not None and stalls > th.max_stalls:
        out.append(f"stalls {stalls} (max {th.max_stalls})")
    if th.termination is not None:
        ends = [str(r.get("termination")) for r in records]
        if any(e != th.termination for e in ends):
            out.append(f"terminations {', '.join(ends)} (all {th.termination})")
    if th.max_contacts_elsewhere is not None and contacts_elsewhere > th.max_contacts_elsewhere:
        out.append(
            f"{contacts_elsewhere} contact(s) away from the unmapped box in an episode"
            f" (max {th.max_contacts_elsewhere})"
        )
    return out


def _timed(scenario: Scenario, suite: SuiteSettings) -> tuple[ScenarioResult, float]:
    t0 = time.perf_counter()
    result = run_scenario(scenario, suite)
    return result, time.perf_counter() - t0


def _report(result: ScenarioResult, wall_s: float) -> None:
    verdict = {True: "pass", False: "FAIL", None: "skipped"}[result.passed]
    detail = "; ".join(result.misses) or result.reason
    print(
        f"{result.name}: {verdict}{' (' + detail + ')' if detail else ''} [{wall_s:.0f} s]",
        file=sys.stderr,
    )


def run_suite(scenarios: Sequence[Scenario], suite: SuiteSettings) -> list[ScenarioResult]:
    """Every scenario, ``suite.workers`` at a time; a line per scenario on stderr as it finishes
    (with its wall seconds); the results in ``scenarios``' order. An interrupt (a signal under
    :func:`~traj_vln_mj.interrupts.signal_flags`) stops every running scenario at its next safe
    point and is raised here."""
    if suite.workers == 1 or len(scenarios) < 2:
        results = []
        for scenario in scenarios:
            result, wall = _timed(scenario, suite)
            _report(result, wall)
            results.append(result)
        return results
    workers = min(suite.workers, len(scenarios))
    done: dict[str, ScenarioResult] = {}
    # each scenario's pool asks for a whole-machine share of one worker: give them a share of
    # `workers` before they start (thread_env leaves variables that are set alone)
    with environment(thread_env(workers)), ThreadPoolExecutor(workers) as pool:
        running: set[Future[tuple[ScenarioResult, float]]] = {
            pool.submit(_timed, s, suite) for s in scenarios
        }
        try:
            while running:
                finished, running = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    result, wall = future.result()
                    _report(result, wall)
                    done[result.name] = result
        finally:
            for future in running:
                future.cancel()
    return [done[s.name] for s in scenarios]


__all__ = [
    "ScenarioResult",
    "SuiteSettings",
    "box_on_path",
    "episode_config",
    "judge",
    "run_scenario",
    "run_suite",
    "scenario_jobs",
]
