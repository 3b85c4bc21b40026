"""--planner-latency and --planning reach the episode config from run, eval, dataset and deploy;
bad values are one-line errors; eval summaries pool the per-call measures."""

from __future__ import annotations

import pytest
import tyro

from traj_vln_mj.episode import EpisodeConfig, PlanningMode


def test_run_takes_both_flags_and_refuses_a_bad_latency_with_exit_2(capsys):
    from traj_vln_mj.run import main, parse_args

    args = parse_args(
        ["plain_room", "go", "--planner-latency", "lognormal:1:0.3", "--planning", "async"]
    )
    assert (args.timing.planner_latency, args.timing.planning) == ("lognormal:1:0.3", "async")
    assert args.episode_config().latency.describe() == "lognormal:1:0.3"
    assert main(["plain_room", "go", "--planner-latency", "soon"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "planner latency 'soon'" in err and "lognormal:MEDIAN:SIGMA" in err


def test_eval_takes_both_flags_and_they_enter_its_identity():
    from traj_vln_mj.eval.__main__ import EvalArgs, identity

    args = tyro.cli(
        EvalArgs,
        args=["plain_room", "--out", "x", "--planner-latency", "1.5", "--planning", "async"],
    )
    ident = identity(args)
    assert (ident["planner_latency"], ident["planning"]) == ("1.5", "async")
    default = tyro.cli(EvalArgs, args=["plain_room", "--out", "x"])
    assert "planner_latency" not in identity(default)  # old results still resume


def test_the_eval_worker_settings_carry_the_timing_across_processes():
    """WorkerSettings.episode is the EpisodeConfig itself; it survives pickling (a worker
    process or a Ray actor gets it) with its parsed latency."""
    import pickle

    from traj_vln_mj.eval.worker import WorkerSettings

    cfg = EpisodeConfig(planner_latency="0.75", planning="async")
    rebuilt = pickle.loads(pickle.dumps(WorkerSettings(episode=cfg))).episode
    assert rebuilt == cfg
    assert rebuilt.latency.seconds == 0.75
    assert rebuilt.planning is PlanningMode.ASYNC


def test_dataset_and_deploy_parse_their_flags():
    from traj_vln_mj.deploy import parse_args

    args = parse_args(
        [
            "go",
            "--planner",
            "http://h:1",
            "--mounts",
            "m.toml",
            "--iface",
            "lo",
            "--planning",
            "async",
        ]
    )
    assert args.planning == "async"
    import inspect

    from traj_vln_mj import dataset

    params = inspect.signature(dataset.export_samples).parameters
    assert params["planner_latency"].default == "0" and params["planning"].default == "sync"
    with pytest.raises(SystemExit):
        dataset.main(["plain_room", "--out", "o", "--planning", "later"])


def test_eval_summaries_pool_the_per_call_measures():
    from traj_vln_mj.eval.summary import summarise

    def record(i, wp):
        metrics = {"ne": 0.1, "os": 1, "sr": 1, "spl": 1, "ndtw": 1, "sdtw": 1, "collisions": 0}
        metrics["waypoint_error_m"] = wp
        return {
            "split": "s",
            "scene": "a",
            "waypoints_per_call": 1,
            "status": "ok",
            "episode_id": str(i),
            "metrics": metrics,
        }

    rows = summarise(
        [
            record(0, {"mean": 0.01, "max": 0.02}),
            record(1, {"mean": 0.03, "max": 0.05}),
            record(2, None),
        ]
    )
    row = rows[0]
    assert row.metrics["waypoint_error_m"].mean == pytest.approx(0.02)
    assert row.metrics["waypoint_error_m_max"].mean == pytest.approx(0.05)
    assert row.metrics["turn_error_deg"].mean is None
