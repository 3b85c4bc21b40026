"""End-to-end batch evaluation over the shipped plain_room episodes (teacher, local workers).

Covers the JSONL, the summary, resume after a real Ctrl-C (SIGINT to the CLI), a crashed worker's
episode retried once, a crash twice recorded as ``crashed``, a failing episode recorded with its
error, a bad episode in a file, and determinism across worker counts.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from eval_support import (
    MisbehavingPlanner,
    episode_dict,
    read_lines,
    stable,
    write_episode_file,
)

from traj_vln_mj.eval.__main__ import main
from traj_vln_mj.eval.jobs import build_jobs
from traj_vln_mj.eval.runner import evaluate
from traj_vln_mj.eval.worker import WorkerSettings

pytestmark = pytest.mark.slow
SCENE = "plain_room"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def shipped_jobs():
    return build_jobs([SCENE])


@pytest.fixture(scope="module")
def two_worker_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval2")
    rc = main([SCENE, "--workers", "2", "--out", str(out), "--no-progress"])
    return out, rc


def test_teacher_two_workers_jsonl_and_summary(two_worker_run, shipped_jobs):
    out, rc = two_worker_run
    assert rc == 0
    lines = read_lines(out / "results.jsonl")
    assert sorted(r["key"] for r in lines) == sorted(j.job_id for j in shipped_jobs)
    assert len({r["worker"] for r in lines}) <= 2
    for r in lines:
        assert r["status"] == "ok" and r["error"] is None and r["attempts"] == 1
        assert r["scene"] == SCENE and r["split"] == "shipped" and r["waypoints_per_call"] == 1
        m = r["metrics"]
        for name in ("ne", "os", "sr", "spl", "ndtw", "sdtw", "collisions"):
            assert math.isfinite(m[name])
        assert 0.0 <= m["sr"] <= m["os"] <= 1.0
    summary = json.loads((out / "summary.json").read_text())
    (group,) = summary["groups"]
    assert (group["split"], group["scene"], group["n"], group["failed"]) == (
        "shipped",
        SCENE,
        len(lines),
        0,
    )
    srs = [r["metrics"]["sr"] for r in lines]
    assert group["metrics"]["sr"]["mean"] == pytest.approx(sum(srs) / len(srs))
    ne = group["metrics"]["ne"]
    assert ne["lo"] <= ne["mean"] <= ne["hi"]
    # the teacher succeeds on its own shipped episodes
    assert group["metrics"]["sr"]["mean"] >= 0.8
    assert json.loads((out / "run.json").read_text())["identity"]["planner"] == "teacher"
    # measured as VLN-CE would: fastdtw on the path resampled every 0.25 m (every 0.1 s control
    # period gave the teacher's near-perfect walks 0.78-0.92), and every record says so
    assert group["metrics"]["ndtw"]["mean"] >= 0.9
    assert {(r["metrics"]["dtw"], r["metrics"]["path_sampling_m"]) for r in lines} == {
        ("fastdtw", 0.25)
    }
    assert group["measures"] == {"dtw": ["fastdtw"], "path_sampling_m": [0.25]}
    ident = json.loads((out / "run.json").read_text())["identity"]
    assert (ident["plant"], ident["depth_noise"], ident["dtw"], ident["path_sampling_m"]) == (
        "kinematic",
        "none",
        "fastdtw",
        0.25,
    )


def test_rerun_of_a_finished_run_runs_nothing(two_worker_run, capsys):
    out, _ = two_worker_run
    before = (out / "results.jsonl").read_bytes()
    assert main([SCENE, "--workers", "2", "--out", str(out), "--no-progress"]) == 0
    assert "ran 0, skipped 5" in capsys.readouterr().err
    assert (out / "results.jsonl").read_bytes() == before


def test_other_settings_refuse_the_folder(two_worker_run, capsys):
    out, _ = two_worker_run
    assert main([SCENE, "--out", str(out), "--seed", "7", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "seed: stored 0, now 7" in err and "another --out" in err


def test_determinism_one_vs_two_workers(two_worker_run, tmp_path):
    out2, _ = two_worker_run
    assert main([SCENE, "--workers", "1", "--out", str(tmp_path), "--no-progress"]) == 0
    one = {r["key"]: stable(r) for r in read_lines(tmp_path / "results.jsonl")}
    two = {r["key"]: stable(r) for r in read_lines(out2 / "results.jsonl")}
    assert one == two


def test_sigint_part_way_then_resume_runs_no_episode_twice(tmp_path):
    out = tmp_path / "out"
    results = out / "results.jsonl"
    cmd = [
        sys.executable,
        "-m",
        "traj_vln_mj.eval",
        SCENE,
        "--workers",
        "2",
        "--sweep",
        "1,2",
        "--out",
        str(out),
        "--no-progress",
    ]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None:
        if results.is_file() and len(results.read_bytes().splitlines()) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the run ended before it could be interrupted: {proc.stderr}"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "rerun the same command to resume" in err
    first = read_lines(results)
    assert 2 <= len(first) < 10
    rerun = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"ran {10 - len(first)}, skipped {len(first)}" in rerun.stderr
    lines = read_lines(results)
    keys = [r["key"] for r in lines]
    assert len(keys) == len(set(keys)) == 10  # every episode run exactly once
    assert lines[: len(first)] == first  # the interrupted run's lines are untouched
    summary = json.loads((out / "summary.json").read_text())
    assert sorted((g["waypoints_per_call"], g["n"]) for g in summary["groups"]) == [(1, 5), (2, 5)]
    assert (out / "sweep.png").stat().st_size > 1000
    assert [
        p["waypoints_per_call"] for p in json.loads((out / "sweep.json").read_text())["points"]
    ] == [1, 2]


@pytest.fixture(scope="module")
def misbehaving_run(tmp_path_factory, shipped_jobs):
    """plain_room + a file with a bad episode; the planner crashes / fails on chosen episodes."""
    tmp = tmp_path_factory.mktemp("misbehave")
    by_id = {j.episode_id: j.episode.instruction for j in shipped_jobs}
    ids = sorted(by_id)
    triggers = {"crash_once": ids[1], "crash": ids[2], "fail": ids[3]}
    bad = write_episode_file(
        tmp / "bad.json",
        [
            episode_dict(
                "bad_start",
                SCENE,
                [1.5, 1.5, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [3.0, 3.0, 0.0],
                "Start inside the box and walk to the middle.",
            )
        ],
    )
    factory = functools.partial(
        MisbehavingPlanner,
        str(tmp),
        crash_once=by_id[ids[1]],
        crash=by_id[ids[2]],
        fail=by_id[ids[3]],
    )
    jobs = build_jobs([SCENE, str(bad)])
    seen: list[str] = []
    outcome = evaluate(
        jobs,
        WorkerSettings(planner="misbehaving", planner_factory=factory),
        tmp / "out",
        workers=2,
        progress=False,
        on_result=lambda r: seen.append(r["key"]),
    )
    return tmp, outcome, triggers, seen


def _by_episode(outcome):
    return {r["episode_id"]: r for r in outcome.records}


def test_crashed_worker_episode_is_retried_once(misbehaving_run):
    tmp, outcome, triggers, _ = misbehaving_run
    rec = _by_episode(outcome)[triggers["crash_once"]]
    assert (tmp / "crashed_once").is_file()
    assert rec["status"] == "ok" and rec["attempts"] == 2 and rec["metrics"] is not None


def test_worker_crashing_twice_is_recorded_as_crashed(misbehaving_run):
    tmp, outcome, triggers, _ = misbehaving_run
    rec = _by_episode(outcome)[triggers["crash"]]
    assert rec["status"] == "crashed" and rec["metrics"] is None and rec["attempts"] == 2
    assert "exited with code 17 on each of 2 attempts" in rec["error"]
    assert len((tmp / "crash_log").read_text().split()) == 2  # tried exactly twice


def test_failing_episodes_are_recorded_and_the_run_goes_on(misbehaving_run):
    tmp, outcome, triggers, seen = misbehaving_run
    recs = _by_episode(outcome)
    failed = recs[triggers["fail"]]
    assert failed["status"] == "error" and failed["attempts"] == 1
    assert failed["error"] == "RuntimeError: the fake planner fails on purpose"
    assert "Traceback" in failed["traceback"]
    bad = recs["bad_start"]
    assert bad["status"] == "error" and bad["split"] == "bad"
    assert "StartPoseError" in bad["error"] and "start" in bad["error"]
    ok = [r for r in outcome.records if r["status"] == "ok"]
    assert len(ok) == 3  # ids[0], ids[4] and the retried one
    lines = read_lines(tmp / "out" / "results.jsonl")
    assert (
        sorted(r["key"] for r in lines) == sorted(seen) == sorted(r["key"] for r in outcome.records)
    )
    assert len(seen) == len(set(seen)) == 6


def test_hung_episode_is_killed_at_the_timeout_and_retried(shipped_jobs, tmp_path):
    job = shipped_jobs[-1]
    factory = functools.partial(
        MisbehavingPlanner, str(tmp_path), hang_once=job.episode.instruction
    )
    t0 = time.monotonic()
    outcome = evaluate(
        [job],
        WorkerSettings(planner="misbehaving", planner_factory=factory),
        tmp_path / "out",
        workers=1,
        progress=False,
        episode_timeout=10,
    )
    (rec,) = outcome.records
    assert (tmp_path / "hung_once").is_file()
    assert rec["status"] == "ok" and rec["attempts"] == 2
    assert 10 <= time.monotonic() - t0 < 120


def test_episode_result_does_not_depend_on_what_the_worker_ran_before(shipped_jobs):
    """With depth noise the sensors' generator is reseeded per episode, the sim state reset."""
    from traj_vln_mj.eval.worker import EvalWorker

    a, b = shipped_jobs[0], shipped_jobs[1]
    settings = WorkerSettings(planner="teacher", depth_noise=True)
    first, second = EvalWorker(settings), EvalWorker(settings)
    try:
        ab = [stable(first.run(j)) for j in (a, b)]
        ba = [stable(second.run(j)) for j in (b, a)]
        again = stable(first.run(a))
    finally:
        first.close()
        second.close()
    for rec in ab + ba:
        assert rec["status"] == "ok", rec["error"]
    assert ab == ba[::-1]
    assert again == ab[0]
