"""What one evaluation worker does, whatever runs it (a local process or a Ray actor).

A worker owns ONE planner for its lifetime and one world at a time: the world of the scene it
last ran, rebuilt only when a job of another scene arrives (one GL context per scene, not per
episode). Before every episode it resets the simulation state and reseeds every random source
from the job's seed, so an episode's result depends on the job alone, never on which worker ran
it or what that worker ran before.
"""

from __future__ import annotations

import math
import os
import random
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.control.profile_ranges import draw_profile
from traj_vln_mj.control.response import ResponsePlant
from traj_vln_mj.episode import EpisodeConfig, EpisodeResult, run_episode
from traj_vln_mj.eval.jobs import Job
from traj_vln_mj.eval.results import SCHEMA
from traj_vln_mj.faults.conditions import apply_conditions
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planners import make_planner
from traj_vln_mj.scene import load_scene
from traj_vln_mj.scene.episodes import validate_episode
from traj_vln_mj.viz.rerun_log import EpisodeRecording
from traj_vln_mj.world import build_world

PlannerFactory = Callable[[], Any]

#: Thread-pool sizes a worker gets (unless already set): OpenBLAS/OpenMP/MKL and Mesa's llvmpipe.
#: OpenBLAS threads busy-wait: two workers with default pools on 2 cores ran each episode 2x
#: slower (bench/bench_eval.py), with one thread each they run in parallel.
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "LP_NUM_THREADS")


#: Mesa llvmpipe threads a worker gets at least (never more than the CPUs): rendering comes in
#: bursts between physics and planning, so two workers on 2 cores render faster with 2 threads
#: each than with 1 (bench/bench_eval.py --lp-threads 2, 23 episodes: 1,603 against 1,474
#: episodes/hour, faster in each of 3 paired runs; docs/eval.md).
LP_MIN_THREADS = 2


def thread_env(workers: int, cpus: int | None = None) -> dict[str, str]:
    """Environment variables giving each of ``workers`` workers its share of the CPUs
    (``cpus // workers`` threads each; llvmpipe at least :data:`LP_MIN_THREADS`).

    Variables the user already set are left alone.
    """
    cpus = cpus or os.cpu_count() or 1
    threads = max(1, cpus // max(1, workers))
    env = {name: str(threads) for name in THREAD_VARS}
    env["LP_NUM_THREADS"] = str(min(cpus, max(LP_MIN_THREADS, threads)))
    return {name: value for name, value in env.items() if name not in os.environ}


@dataclass(frozen=True, kw_only=True)
class WorkerSettings:
    """Everything a worker needs besides its jobs (picklable; sent once per worker).

    ``planner_factory`` builds the worker's planner (default: ``make_planner(planner)``); a
    picklable top-level callable, so it can be replaced in tests or by a caller's own planner.
    ``episode`` is the :class:`traj_vln_mj.episode.EpisodeConfig` every episode runs with, its
    ``waypoints_per_call`` and ``seed`` replaced by the job's (it pickles: plain frozen data).
    """

    planner: str = "teacher"
    planner_token_file: str | None = None
    """The token file of a planner server (``--planner-token-file``; read by each worker)."""
    planner_factory: PlannerFactory | None = None
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    depth_noise: bool = False
    plant: PlantKind = PlantKind.KINEMATIC
    """Which plant realises the twists (``kinematic``, ``physics``, ``response``; see
    ``build_world``)."""
    guard: Guard = Guard.ON
    """``on``: the simulation keeps the robot off obstacles before contact; ``off``: contact
    (:mod:`traj_vln_mj.control.guard`)."""
    profile_seed: int = 0
    """Run seed of a profile sweep's draws (a job's ``profile`` is the draw's index)."""
    runs_dir: str | None = None
    video: bool = False
    rerun: bool = False
    """With ``runs_dir``: also write each run folder's ``episode.rrd`` (needs the viz extra)."""
    mounts: dict[str, Any] | None = None
    """Camera mounts the world renders with (``CameraMount`` by name; None: the shipped ones)."""
    believed_mounts: dict[str, Any] | None = None
    """Mounts the robot plans and deprojects with (calibration-error study; None: the true)."""
    robot_xml: str | None = None
    """Another G1 MJCF (None: the bundled one)."""
    lockstep: int = 1
    """Episodes a worker runs at once, their planner calls answered together in batches
    (:mod:`traj_vln_mj.eval.lockstep`; 1: one episode at a time)."""
    response_profile: Any = None
    """The simulated response profile of ``plant="response"`` (a
    :class:`~traj_vln_mj.control.response.ResponseProfile`; None: the shipped one): the fault
    suite's conditions (:mod:`traj_vln_mj.faults`)."""
    unmapped_boxes: tuple[tuple[float, float, float, float], ...] = ()
    """Boxes ``(x, y, half_x, half_y)`` (world m) the robot's body meets but the scene's map does
    not hold (``build_world``'s ``unmapped_boxes``: physics collision boxes; the kinematic and
    response plants need the guard off; the fault suite's ``blocked``)."""

    def make_planner(self) -> Any:
        """Build the planner this worker uses for all its episodes."""
        if self.planner_factory is not None:
            return self.planner_factory()

        return make_planner(self.planner, token_file=self.planner_token_file)


def planner_factory_for(spec: str) -> PlannerFactory:
    """The default factory: ``make_planner(spec)`` (picklable)."""

    return partial(make_planner, spec)


def _reseed(world: Any, seed: int) -> None:
    """Reset the simulation and every random source an episode may draw from."""
    import mujoco
    import numpy as np

    mujoco.mj_resetData(world.model, world.data)
    world.sensors.reseed(seed)
    random.seed(seed)
    np.random.seed(seed)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.manual_seed(seed)


class EvalWorker:
    """Runs jobs one at a time; :meth:`run` never raises for a failing episode.

    ``planner``: the planner to use (default: ``settings.make_planner()``; a lockstep slot's
    :class:`~traj_vln_mj.eval.lockstep.SlotPlanner`).
    """

    def __init__(self, settings: WorkerSettings, planner: Any = None) -> None:
        self.settings = settings
        self.planner = planner if planner is not None else settings.make_planner()
        self.planner_name = str(getattr(self.planner, "name", settings.planner))
        self._scene_source: str | None = None
        self._scene: Any = None
        self._world: Any = None
        self._scene_error: str | None = None

    def _world_for(self, job: Job) -> Any:
        """The world of the job's scene on the storey its episode starts on (built once per
        scene and storey in a row)."""
        if job.scene_source != self._scene_source:
            self.close_world()
            self._scene_source = job.scene_source
            self._scene_error = None
            try:
                self._scene = load_scene(job.scene_source)
            except Exception as exc:  # one bad scene fails its episodes, not the run
                self._scene_error = _describe(exc, f"loading scene {job.scene_source!r}")
                raise
        elif self._scene_error is not None:
            raise _SceneUnavailableError(self._scene_error)
        scene = self._scene.for_start(episode=job.episode)
        if self._world is None or self._world.scene.storey != scene.storey:
            if self._world is not None:
                self._world.close()
                self._world = None
            self._world = build_world(
                scene,
                mounts=self.settings.mounts,
                robot_xml=self.settings.robot_xml,
                depth_noise=self.settings.depth_noise,
                seed=job.seed,
                plant=self.settings.plant,
                guard=self.settings.guard,
                unmapped_boxes=self.settings.unmapped_boxes,
            )
        return self._world

    def close_world(self) -> None:
        """Free the world (its GL contexts: call from the thread that rendered with them)."""
        try:
            if self._world is not None:
                self._world.close()
        finally:
            self._world = None
            self._scene = None

    def run(self, job: Job, attempt: int = 1) -> dict[str, Any]:
        """Run one job and return its result record (``status`` ok or error)."""

        record = base_record(job, attempt)
        record["planner"] = self.planner_name
        record["worker"] = f"{os.uname().nodename}:{os.getpid()}"
        t0 = time.perf_counter()
        try:
            result = self._run_episode(job, record)
        except _SceneUnavailableError as exc:
            record.update(status="error", error=str(exc))
        except Exception as exc:
            record.update(
                status="error", error=_describe(exc), traceback=traceback.format_exc(limit=20)
            )
        else:
            record.update(result_fields(result))
        if record["status"] != "ok" and record.get("start_geodesic_m") is None:
            record["start_geodesic_m"] = self._start_geodesic(job)
        record["wall_s"] = round(time.perf_counter() - t0, 4)
        return record

    def _prepared_world(self, job: Job, record: dict[str, Any]) -> Any:
        """The job's world with its conditions (a profile draw, recorded in ``record``, or the
        fault suite's response profile and unmapped boxes), its episode validated on it."""
        world = self._world_for(job)
        if job.profile is not None:
            record["profile_values"] = self._use_profile(world, job.profile)
        elif self.settings.response_profile is not None or self.settings.unmapped_boxes:
            apply_conditions(world, self.settings.response_profile, self.settings.unmapped_boxes)
        validate_episode(
            job.episode, world.scene.walkable, f"{job.source} episode {job.episode_id!r}"
        )
        return world

    def _out_dir(self, job: Job) -> Path | None:
        """The job's run folder (``runs_dir/SCENE/EPISODE/wN[/pK]``), None without runs_dir."""
        if self.settings.runs_dir is None:
            return None
        out_dir = Path(self.settings.runs_dir) / job.scene / job.episode_id
        out_dir = out_dir / f"w{job.waypoints_per_call}"
        return out_dir / f"p{job.profile}" if job.profile is not None else out_dir

    def _run_episode(self, job: Job, record: dict[str, Any]) -> EpisodeResult:
        """The job's episode on its world (reseeded from the job), recorded as asked."""
        world = self._prepared_world(job, record)
        config = replace(
            self.settings.episode, waypoints_per_call=job.waypoints_per_call, seed=job.seed
        )
        _reseed(world, job.seed)
        out_dir = self._out_dir(job)
        recording = None
        if out_dir is not None and self.settings.rerun:
            recording = EpisodeRecording(
                out_dir / "episode.rrd", world, believed_mounts=self.settings.believed_mounts
            )
        result = run_episode(
            world.episode_io(self.settings.believed_mounts),
            self.planner,
            config,
            episode=job.episode,
            out_dir=out_dir,
            video=self.settings.video,
            on_call=recording.on_call if recording is not None else None,
        )
        if recording is not None and result.out_dir is not None:
            recording.finish(result, path=Path(result.out_dir) / "episode.rrd")
        return result

    def _use_profile(self, world: Any, index: int) -> dict[str, float]:
        """Give the world's response plant profile draw ``index``; returns the drawn values."""

        base = getattr(world.plant, "base", None)
        if not isinstance(world.plant, ResponsePlant) or base is None:
            raise TypeError("a profile sweep needs the response plant (--plant response)")
        draw = draw_profile(index, seed=self.settings.profile_seed)
        world.plant = ResponsePlant(base, draw.profile)
        return draw.values

    def _start_geodesic(self, job: Job) -> float | None:
        """Start-to-goal geodesic (m) of a failed job's episode, if its scene is loaded."""
        if self._scene is None or self._scene_source != job.scene_source:
            return None
        try:
            d = float(
                self._scene.walkable.geodesic_distance(job.episode.start[:2], job.episode.goal[:2])
            )
        except Exception:  # a failure record must be written whatever this raises
            return None
        return d if math.isfinite(d) else None

    def close(self) -> None:
        """Free the world's renderers and the planner."""
        try:
            self.close_world()
        finally:
            close = getattr(self.planner, "close", None)
            if callable(close):
                close()


class _SceneUnavailableError(Exception):
    """The job's scene failed to load earlier in this worker (message: that error)."""


def _describe(exc: BaseException, context: str | None = None) -> str:
    text = f"{type(exc).__name__}: {exc}"
    return f"{context}: {text}" if context else text


def result_fields(result: EpisodeResult) -> dict[str, Any]:
    """The fields of a finished episode's record: ``status`` ok with its measures, or error
    (no goal, so no metrics; or the planner raised: recorded, and counted as failed)."""
    fields: dict[str, Any] = {
        "status": "ok",
        "termination": result.termination,
        "falls": result.falls,
        "contacts": len(getattr(result, "contact_times", ())),
        "metrics": result.metrics.as_dict() if result.metrics is not None else None,
        "run_dir": str(result.out_dir) if result.out_dir is not None else None,
    }
    if result.metrics is None:
        fields.update(status="error", error="the episode has no goal, so no metrics")
    elif result.termination is Termination.PLANNER_ERROR:
        last = result.calls[-1]
        fields.update(status="error", error=last.error, traceback=last.error_traceback)
    return fields


def base_record(job: Job, attempt: int) -> dict[str, Any]:
    """The identity fields every result line carries."""
    return {
        "schema": SCHEMA,
        "key": job.job_id,
        "split": job.split,
        "scene": job.scene,
        "episode_id": job.episode_id,
        "waypoints_per_call": job.waypoints_per_call,
        **({"profile": job.profile} if job.profile is not None else {}),
        "seed": job.seed,
        "source": job.source,
        "instruction": job.episode.instruction,
        "attempts": attempt,
        "status": None,
        "termination": None,
        "metrics": None,
        "error": None,
        # what a failed episode's NE counts as in the --max-ne gate (eval.thresholds)
        "start_geodesic_m": _finite_or_none(getattr(job.episode, "geodesic_distance", None)),
    }


def _finite_or_none(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def crashed_record(job: Job, attempt: int, reason: str) -> dict[str, Any]:
    """The record of a job whose worker died on it on every attempt."""
    record = base_record(job, attempt)
    record.update(status="crashed", error=reason)
    return record
