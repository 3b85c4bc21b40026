"""``python -m traj_vln_mj.eval EPISODES... --planner P --workers N --out DIR``: batch evaluation.

EPISODES are episode files (ours ``.json``, VLN-CE ``.json.gz``) or shipped scene names (their
episodes). Writes ``DIR/results.jsonl`` (one line per finished episode, as it finishes),
``DIR/summary.json`` and, with ``--sweep``, ``DIR/sweep.png`` + ``DIR/sweep.json``. Rerunning the
same command resumes: finished episodes are skipped. Exit codes: 0 done, 1 some episodes failed,
2 bad input, 130 interrupted (rerun to resume).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from traj_vln_mj.errors import TrajVlnError


@dataclass(kw_only=True)
class EvalArgs:
    """Evaluate a planner over many episodes, in local worker processes or on a Ray cluster."""

    episodes: Annotated[tuple[str, ...], tyro.conf.Positional]
    """Episode files (.json ours, .json.gz VLN-CE) or shipped scene names."""
    out: Path
    """Output folder: results.jsonl, summary.json, sweep.png. Rerun with it to resume."""
    planner: str = "teacher"
    """teacher | pixel-goal | a checkpoint directory | a policy card | http://HOST:PORT."""
    workers: int = 1
    """Worker processes (or Ray actors); each builds its own planner and renderer."""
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
    episode_timeout: float | None = None
    """Seconds an episode may take (the first of a scene in a worker also loads the scene); over
    it the worker is killed and the episode retried once."""
    progress: bool = True
    """Show the progress bar (stderr)."""


def identity(args: EvalArgs) -> dict:
    """The settings results depend on (stored in OUT/run.json; a resume must match them)."""
    return {
        "planner": args.planner,
        "seed": args.seed,
        "max_calls": args.max_calls,
        "max_moves_per_call": args.max_moves_per_call,
        "execution": args.execution,
        **measurement_identity(args),
    }


def measurement_identity(args: EvalArgs) -> dict:
    """How results are measured: the plant, the depth-noise model (its parameters, or "none") and
    the metrics settings (DTW method, executed-path sampling, success distance)."""
    from dataclasses import asdict

    from traj_vln_mj.metrics import MetricsConfig
    from traj_vln_mj.sensors import DepthNoise

    plant = getattr(args, "plant", "kinematic")
    return {
        "plant": str(getattr(plant, "value", plant)),
        "depth_noise": asdict(DepthNoise()) if args.depth_noise else "none",
        **MetricsConfig().as_dict(),
    }


def execute(args: EvalArgs) -> int:
    """Run the evaluation the arguments describe; returns the exit code."""
    from traj_vln_mj.episode import EpisodeConfig
    from traj_vln_mj.eval.jobs import build_jobs, parse_sweep
    from traj_vln_mj.eval.runner import evaluate
    from traj_vln_mj.eval.summary import format_table, summarise, write_summary
    from traj_vln_mj.eval.sweep import plot_sweep, sweep_points, write_sweep_json
    from traj_vln_mj.eval.worker import WorkerSettings, episode_settings

    sweep = parse_sweep(args.sweep)
    config = EpisodeConfig(
        max_calls=args.max_calls,
        max_moves_per_call=args.max_moves_per_call,
        execution=args.execution,
        waypoints_per_call=args.waypoints_per_call,
    )
    jobs = build_jobs(
        args.episodes,
        waypoints=sweep or (args.waypoints_per_call,),
        seed=args.seed,
        scene=args.scene,
        scene_root=args.scene_root,
    )
    settings = WorkerSettings(
        planner=args.planner,
        episode=episode_settings(config),
        depth_noise=args.depth_noise,
        runs_dir=str(args.out / "runs") if args.save_runs else None,
        video=args.video,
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
    except KeyboardInterrupt:
        print(
            f"interrupted; finished episodes are in {args.out / 'results.jsonl'}: rerun the "
            "same command to resume",
            file=sys.stderr,
        )
        return 130
    print(f"ran {outcome.ran}, skipped {outcome.skipped} already finished", file=sys.stderr)
    rows = summarise(outcome.records)
    write_summary(rows, args.out / "summary.json")
    print(format_table(rows))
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
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    try:
        args = tyro.cli(
            EvalArgs,
            args=list(sys.argv[1:] if argv is None else argv),
            prog="python -m traj_vln_mj.eval",
        )
        return execute(args)
    except TrajVlnError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


__all__ = ["EvalArgs", "execute", "identity", "main"]

if __name__ == "__main__":
    sys.exit(main())
