"""A few episodes through a local Ray instance (skipped when the optional ``ray`` extra is absent).

The per-episode results must equal the local-process backend's: the backend is only transport.
"""

from __future__ import annotations

import pytest
from eval_support import read_lines, stable

ray = pytest.importorskip("ray", reason="ray is an optional extra: pip install -e '.[ray]'")

from traj_vln_mj.eval.jobs import build_jobs  # noqa: E402
from traj_vln_mj.eval.runner import evaluate  # noqa: E402
from traj_vln_mj.eval.worker import WorkerSettings  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def local_ray():
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    if started:
        ray.shutdown()


def test_episodes_through_local_ray_match_local_workers(local_ray, tmp_path):
    jobs = build_jobs(["plain_room"])[:3]
    settings = WorkerSettings(planner="teacher")
    via_ray = evaluate(jobs, settings, tmp_path / "ray", workers=2, ray="local", progress=False)
    assert via_ray.ran == 3
    lines = read_lines(tmp_path / "ray" / "results.jsonl")
    assert sorted(r["key"] for r in lines) == sorted(j.job_id for j in jobs)
    assert all(r["status"] == "ok" and r["metrics"] is not None for r in lines)
    assert len({r["worker"] for r in lines}) <= 2
    # resume through Ray skips what is done
    again = evaluate(jobs, settings, tmp_path / "ray", workers=2, ray="local", progress=False)
    assert (again.ran, again.skipped) == (0, 3)
    local = evaluate(jobs, settings, tmp_path / "local", workers=1, progress=False)
    assert {r["key"]: stable(r) for r in via_ray.records} == {
        r["key"]: stable(r) for r in local.records
    }
    assert ray.is_initialized()  # the pool did not shut down the Ray the caller started


def test_dead_ray_actor_episode_is_retried_once(local_ray, tmp_path):
    import functools

    import eval_support
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(eval_support)  # Ray workers do not see tests/
    jobs = build_jobs(["plain_room"])[:2]
    factory = functools.partial(
        eval_support.MisbehavingPlanner, str(tmp_path), crash_once=jobs[0].episode.instruction
    )
    out = evaluate(
        jobs,
        WorkerSettings(planner="misbehaving", planner_factory=factory),
        tmp_path / "out",
        workers=2,
        ray="local",
        progress=False,
    )
    recs = {r["episode_id"]: r for r in out.records}
    assert (tmp_path / "crashed_once").is_file()
    assert recs[jobs[0].episode_id]["status"] == "ok"
    assert recs[jobs[0].episode_id]["attempts"] == 2
    assert recs[jobs[1].episode_id]["attempts"] == 1
