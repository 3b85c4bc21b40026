"""``python -m traj_vln_mj.eval EPISODES... --planner P --workers N --out DIR``: batch evaluation.

EPISODES are episode files (ours ``.json``, VLN-CE ``.json.gz``) or shipped scene names (their
episodes). Writes ``DIR/results.jsonl`` (one line per finished episode, as it finishes),
``DIR/summary.json``, ``DIR/summary.png`` (SR, NE, nDTW, collisions per scene and setting) and,
with ``--sweep``, ``DIR/sweep.png`` + ``DIR/sweep.json``. Rerunning the
same command resumes: finished episodes are skipped. Exit codes (:class:`outcomes.EvalExit`):
0 done, 1 some episodes failed or crashed, 2 bad input, 3 a ``--min-sr`` / ``--min-ndtw`` /
``--min-spl`` / ``--max-ne`` threshold not met (judged on the overall group, failed episodes
counting as failures: :mod:`traj_vln_mj.eval.thresholds`; it takes precedence over 1), 130
interrupted by SIGINT, 143 by SIGTERM (rerun to resume; the signal only sets a flag, which the
scheduler checks between its steps: finished episodes stay in ``results.jsonl``, the episodes in
flight are stopped with their workers and run again on resume). A folder is locked to its
settings (``run.json``) only once it holds a result, so a run that failed at start does not
refuse the corrected rerun.
"""

from __future__ import annotations

import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from traj_vln_mj.control.locomotion import require_policy
from traj_vln_mj.control.profile_ranges import DEFAULT_RANGES_PATH, load_profile_ranges
from traj_vln_mj.episode import EpisodeConfig
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.eval.jobs import build_jobs, parse_sweep
from traj_vln_mj.eval.profile_sweep import (
    append_sweep_panel,
    format_sweep_table,
    sweep_rows,
    worst_profile,
)
from traj_vln_mj.eval.runner import evaluate
from traj_vln_mj.eval.summary import format_table, summarise, write_summary
from traj_vln_mj.eval.sweep import plot_summary, plot_sweep, sweep_points, write_sweep_json
from traj_vln_mj.eval.thresholds import Thresholds, check_thresholds
from traj_vln_mj.eval.worker import WorkerSettings, episode_settings
from traj_vln_mj.interrupts import exit_with, received, signal_flags, signal_name
from traj_vln_mj.metrics import MetricsConfig
from traj_vln_mj.outcomes import EvalExit, signal_exit_code
from traj_vln_mj.robot import load_mounts, robot_spec
from traj_vln_mj.robot.model import check_believed_mounts
from traj_vln_mj.sensors import DepthNoise
from traj_vln_mj.viz.rerun_log import require_rerun


@dataclass(kw_only=True)
class EvalArgs:
    """Evaluate a planner over many episodes, in local worker processes or on a Ray cluster."""

    episodes: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Episode files (.json ours, .json.gz VLN-CE) or shipped scene names."""
    out: Path
    """Output folder: results.jsonl, summary.json, sweep.png. Rerun with it to resume."""
    planner: str = "teacher"
    """teacher | pixel-goal | a checkpoint directory | a policy card | http://HOST:PORT."""
    planner_token_file: Path | None = None
    """File holding the token of a --planner http:// server that needs one (else the environment
    variable TRAJVLN_PLANNER_TOKEN); docs/deploy.md."""
    workers: int = 1
    """Worker processes (or Ray actors); each builds its own planner and renderer."""
    lockstep: int = 1
    """Episodes each worker runs at once, their planner calls answered together in one batch
    (a VLM planner: one padded forward pass for all); same results as one at a time."""
    ray: str | None = None
    """Run the workers on Ray: a cluster ADDRESS (ray://HOST:10001, HOST:6379, auto) or 'local'."""
    sweep: str | None = None
    """Comma-separated waypoints-per-call values, e.g. 1,2,4,8 (Fig. 4 sweep plot)."""
    waypoints_per_call: int = 1
    """Waypoints executed per trajectory prediction when there is no --sweep."""
    seed: int = 0
    """Run seed; each episode's seed derives from it and the episode id."""
    max_calls: int = 80
    """Most planner calls per episode."""
    max_moves_per_call: int = 8
    """Pixel-goal execution: most 0.25 m moves per conversation."""
    execution: Literal["auto", "trajectory", "pixel-goal"] = "auto"
    depth_noise: bool = False
    """Add D435-like stereo depth noise (seeded per episode)."""
    planner_latency: str = "0"
    """Seconds each planner attempt takes in simulated time (the robot keeps stepping
    meanwhile): 0 (none, the paper's protocol), SECONDS, lognormal:MEDIAN:SIGMA, measured (each
    call's wall time) or trace:RUN_DIR (an earlier run's, e.g. a deploy run's; docs/deploy.md)."""
    planning: Literal["sync", "async"] = "sync"
    """sync: stop, wait until settled, capture, think, act (the paper's loop); async: follow the
    current plan while the next call is made (at most one in flight)."""
    plant: Literal["kinematic", "physics", "response"] = "kinematic"
    """What realises the twists: kinematic (mink, exact), physics (the G1 walking in MuJoCo on
    its locomotion policy; needs the physics extra) or response (the kinematic base behind the
    G1 controller's measured response, assets/g1/response.toml)."""
    guard: Literal["on", "off"] = "on"
    """Simulation-only safety net: on keeps the robot off obstacles before contact (the walkable
    grid refuses or slides the move); off lets it touch them (kinematic/response: it stops at the
    bump; physics: it collides and may trip). Contacts: contact_times in episode.json."""
    profile_sweep: int | None = None
    """With --plant response: run every episode under N response profiles, each value drawn
    uniformly over its plausible range (assets/g1/response_ranges.toml, seeded by --seed); report
    per episode and scene the min SR, max NE and their spread, and the worst-profile SR."""
    scene: str | None = None
    """Run every episode of the files in this scene (name or path), ignoring their scene_id."""
    scene_root: Path | None = None
    """Folder holding VLN-CE scene meshes: SCENE_ROOT/<scene_id> (e.g. mp3d/X/X.glb)."""
    limit: int | None = None
    """Run at most this many of the remaining episodes, then stop (resume later)."""
    retry_failed: bool = False
    """Also rerun episodes recorded as failed or crashed."""
    save_runs: bool = False
    """Write a run folder per episode under OUT/runs (episode.json, map.png)."""
    video: bool = False
    """With --save-runs: also write each episode's video (slow)."""
    rerun: bool = False
    """With --save-runs: also write each episode's episode.rrd (needs the viz extra)."""
    episode_timeout: float | None = None
    """Seconds an episode may take (the first of a scene in a worker also loads the scene); over
    it the worker is killed and the episode retried once."""
    progress: bool = True
    """Show the progress bar (stderr)."""
    mounts: Path | None = None
    """Camera mounts TOML the simulator renders with (default assets/g1/mounts.toml)."""
    believed_mounts: Path | None = None
    """Mounts TOML the robot plans and deprojects with (calibration error at scale)."""
    robot_xml: Path | None = None
    """Another G1 MJCF (e.g. MuJoCo Menagerie's) with the official body names."""
    min_sr: float | None = None
    """CI gate: exit 3 unless the overall SR (fraction, failed episodes count 0) is >= this."""
    min_ndtw: float | None = None
    """CI gate: least overall nDTW (fraction)."""
    min_spl: float | None = None
    """CI gate: least overall SPL (fraction)."""
    max_ne: float | None = None
    """CI gate: most overall NE (m; a failed episode counts its start geodesic, else inf)."""


def identity(args: EvalArgs) -> dict:
    """The settings results depend on (stored in OUT/run.json; a resume must match them)."""
    return {
        "planner": args.planner,
        "seed": args.seed,
        "max_calls": args.max_calls,
        "max_moves_per_call": args.max_moves_per_call,
        "execution": args.execution,
        **timing_identity(args),
        **measurement_identity(args),
        **profile_identity(args),
        **camera_identity(args),
    }


def timing_identity(args: EvalArgs) -> dict:
    """The planner latency and planning mode, where they differ from the defaults (so results
    from before they existed still resume)."""
    out = {}
    if getattr(args, "planner_latency", "0") not in ("0", "0.0"):
        out["planner_latency"] = str(args.planner_latency)
    if getattr(args, "planning", "sync") != "sync":
        out["planning"] = str(args.planning)
    return out


def measurement_identity(args: EvalArgs) -> dict:
    """How results are measured: the plant, the depth-noise model (its parameters, or "none") and
    the metrics settings (DTW method, executed-path sampling, success distance)."""
    from dataclasses import asdict

    plant = getattr(args, "plant", "kinematic")
    return {
        "plant": str(getattr(plant, "value", plant)),
        # the guard off changes the results (absent when on: folders from before the option)
        **({"guard": "off"} if str(getattr(args, "guard", "on")) == "off" else {}),
        "depth_noise": asdict(DepthNoise()) if args.depth_noise else "none",
        **MetricsConfig().as_dict(),
    }


def profile_identity(args: EvalArgs) -> dict:
    """A profile sweep's ranges file by content (absent without a sweep; the number of draws is
    not part of it: draw i is the same for any N, so a larger N resumes a smaller one)."""
    if getattr(args, "profile_sweep", None) is None:
        return {}
    import hashlib

    digest = hashlib.sha256(DEFAULT_RANGES_PATH.read_bytes()).hexdigest()[:16]
    return {"profile_ranges": digest}


def camera_identity(args: EvalArgs) -> dict:
    """The camera files results depend on, by content (sha256; None: the shipped default)."""
    import hashlib

    def digest(path: Path | None) -> str | None:
        return None if path is None else hashlib.sha256(path.read_bytes()).hexdigest()[:16]

    return {
        "mounts": digest(args.mounts),
        "believed_mounts": digest(args.believed_mounts),
        "robot_xml": digest(args.robot_xml),
    }


def load_cameras(args: EvalArgs) -> tuple[dict | None, dict | None]:
    """(mounts, believed mounts) of the arguments, checked against the robot model up front."""

    mounts = load_mounts(args.mounts) if args.mounts is not None else None
    robot_spec(mounts or load_mounts(), args.robot_xml)  # --robot-xml and --mounts parents
    believed = None
    if args.believed_mounts is not None:
        believed = load_mounts(args.believed_mounts)
        check_believed_mounts(
            believed,
            mounts or load_mounts(),
            cameras=(EpisodeConfig().down_camera,),
            robot_xml=args.robot_xml,
        )
    return mounts, believed


def execute(args: EvalArgs) -> int:
    """Run the evaluation the arguments describe; returns the exit code."""

    sweep = parse_sweep(args.sweep)
    gate = Thresholds(
        min_sr=args.min_sr, min_ndtw=args.min_ndtw, min_spl=args.min_spl, max_ne=args.max_ne
    )
    if args.profile_sweep is not None:
        if args.plant != "response":
            raise ConfigError(
                f"--profile-sweep draws response profiles: use it with --plant response, "
                f"not {args.plant}"
            )
        if args.profile_sweep < 1:
            raise ConfigError(f"--profile-sweep must be >= 1, got {args.profile_sweep}")

        load_profile_ranges()  # a broken ranges file is bad input before any job runs
    mounts, believed = load_cameras(args)
    if args.plant == "physics":  # a missing policy package is bad input, before any job runs
        require_policy()
    if args.rerun:
        if not args.save_runs:
            raise ConfigError("--rerun writes into the run folders: add --save-runs")

        require_rerun()
    config = EpisodeConfig(
        max_calls=args.max_calls,
        max_moves_per_call=args.max_moves_per_call,
        execution=args.execution,
        waypoints_per_call=args.waypoints_per_call,
        planner_latency=args.planner_latency,
        planning=args.planning,
    )
    jobs = build_jobs(
        args.episodes,
        waypoints=sweep or (args.waypoints_per_call,),
        seed=args.seed,
        scene=args.scene,
        scene_root=args.scene_root,
        profiles=args.profile_sweep,
    )
    settings = WorkerSettings(
        planner=args.planner,
        planner_token_file=str(args.planner_token_file) if args.planner_token_file else None,
        episode=episode_settings(config),
        depth_noise=args.depth_noise,
        plant=args.plant,
        guard=args.guard,
        profile_seed=args.seed,
        runs_dir=str(args.out / "runs") if args.save_runs else None,
        video=args.video,
        rerun=args.rerun,
        mounts=mounts,
        believed_mounts=believed,
        robot_xml=str(args.robot_xml) if args.robot_xml is not None else None,
        lockstep=args.lockstep,
    )
    n_scenes = len({j.scene for j in jobs})
    print(
        f"{len(jobs)} episode runs in {n_scenes} scene(s), planner {args.planner}, "
        f"{args.workers} worker(s){' on Ray ' + args.ray if args.ray else ''} -> {args.out}",
        file=sys.stderr,
    )
    try:
        outcome = evaluate(
            jobs,
            settings,
            args.out,
            workers=args.workers,
            ray=args.ray,
            identity=identity(args),
            limit=args.limit,
            retry_failed=args.retry_failed,
            progress=args.progress,
            episode_timeout=args.episode_timeout,
        )
    except KeyboardInterrupt as exc:
        signum = getattr(exc, "signum", None) or received() or signal.SIGINT
        print(
            f"interrupted ({signal_name(signum)}); finished episodes are in "
            f"{args.out / 'results.jsonl'}: rerun the same command to resume",
            file=sys.stderr,
        )
        return signal_exit_code(signum)
    print(f"ran {outcome.ran}, skipped {outcome.skipped} already finished", file=sys.stderr)
    if args.plant != "kinematic":
        falls = sum(int(r.get("falls") or 0) for r in outcome.records)
        n = len(outcome.records)
        print(f"plant {args.plant}: {falls} falls in {n} episodes", file=sys.stderr)
    rows = summarise(outcome.records)
    write_summary(rows, args.out / "summary.json")
    if rows:
        plot_summary(rows, args.out / "summary.png")
    print(format_table(rows))
    if args.profile_sweep is not None:
        table, worst = sweep_rows(outcome.records), worst_profile(outcome.records)
        print(format_sweep_table(table, worst))
        if rows:
            append_sweep_panel(args.out / "summary.png", table, worst)
    if sweep is not None:
        points = sweep_points(rows)
        if points:
            write_sweep_json(points, args.out / "sweep.json")
            print(f"sweep plot: {plot_sweep(points, args.out / 'sweep.png')}")
    failed = [r for r in outcome.records if r.get("status") != "ok"]
    for rec in failed[:10]:
        print(f"failed {rec['key']} ({rec['status']}): {rec.get('error')}", file=sys.stderr)
    if len(failed) > 10:
        print(
            f"... and {len(failed) - 10} more failed episodes (see results.jsonl)", file=sys.stderr
        )
    missing = len(jobs) - len(outcome.records)
    if missing:
        print(f"{missing} episode runs not run yet (--limit); rerun to continue", file=sys.stderr)
    if gate.bounds():
        misses = check_thresholds(outcome.records, gate)
        for miss in misses:
            print(f"threshold missed: {miss.describe()}", file=sys.stderr)
        if misses:
            return EvalExit.THRESHOLD_MISSED
        print(
            "thresholds met: " + ", ".join(f"--{k}-{m} {v:g}" for m, k, v in gate.bounds()),
            file=sys.stderr,
        )
    return EvalExit.EPISODES_FAILED if failed else EvalExit.OK


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code (a signal: 128 + its number, SIGINT 130,
    SIGTERM 143; it only sets a flag, checked between scheduling steps and episodes)."""
    with signal_flags():
        try:
            args = tyro.cli(
                EvalArgs,
                args=list(sys.argv[1:] if argv is None else argv),
                prog="python -m traj_vln_mj.eval",
            )
            code = execute(args)
        except TrajVlnError as exc:
            if received() is None:
                print(f"error: {exc}", file=sys.stderr)
                return EvalExit.BAD_INPUT
            code = None
        except KeyboardInterrupt:  # before or after the episodes (during them: execute's)
            code = None
        signum = received()
        if signum is None:
            return int(code if code is not None else EvalExit.INTERRUPTED)
        if code != signal_exit_code(signum):  # execute printed no interruption line
            print(f"interrupted ({signal_name(signum)})", file=sys.stderr)
        return signal_exit_code(signum)


__all__ = ["EvalArgs", "execute", "identity", "main"]

if __name__ == "__main__":
    exit_with(main)
