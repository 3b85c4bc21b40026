"""Episodes in lockstep (``eval --lockstep N``): the batcher, and results equal to sequential."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import pytest
from eval_support import read_lines, stable
from tiny_support import tiny_card

from traj_vln_mj.episode import EpisodeConfig
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.jobs import build_jobs
from traj_vln_mj.eval.lockstep import Batcher, LockstepWorker
from traj_vln_mj.eval.runner import evaluate
from traj_vln_mj.eval.worker import EvalWorker, WorkerSettings

SCENE = "plain_room"


@dataclass(frozen=True)
class _Request:
    text: str
    call_index: int = 0


class _Doubler:
    """A batch planner whose answer is its request's text doubled; it records each batch's
    sessions."""

    def __init__(self) -> None:
        self.batches: list[list[str]] = []
        self.fail = False

    def stage1_batch(self, requests):
        self.batches.append([r.session for r in requests])
        if self.fail:
            raise RuntimeError("the batch failed")
        return [r.request.text * 2 for r in requests]

    stage2_batch = stage1_batch


def _episode(batcher: Batcher, planner, session: str, calls: int, out: dict) -> None:
    batcher.join(session)
    try:
        out[session] = [
            batcher.ask(session, 1, _Request(f"{session}.{i}", i), planner)[0] for i in range(calls)
        ]
    except RuntimeError as exc:
        out[session] = str(exc)
    finally:
        batcher.leave(session)


def test_batcher_answers_once_every_episode_waits():
    """Three episodes of 3, 1 and 2 calls: each batch holds every episode still in flight, and
    each answer goes to the episode that asked."""
    batcher, planner, out = Batcher(), _Doubler(), {}
    calls = {"a": 3, "b": 1, "c": 2}
    for s in calls:  # all in flight before any asks: the batches are then fully determined
        batcher.join(s)
    threads = [
        threading.Thread(
            target=lambda s=s: _episode_joined(batcher, planner, s, calls[s], out), daemon=True
        )
        for s in calls
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert out == {s: [f"{s}.{i}" * 2 for i in range(n)] for s, n in calls.items()}
    assert [sorted(b) for b in planner.batches] == [["a", "b", "c"], ["a", "c"], ["a"]]
    assert [len(r.sessions) for r in batcher.history] == [3, 2, 1]


def _episode_joined(batcher: Batcher, planner, session: str, calls: int, out: dict) -> None:
    try:
        out[session] = [
            batcher.ask(session, 1, _Request(f"{session}.{i}", i), planner)[0] for i in range(calls)
        ]
    finally:
        batcher.leave(session)


def test_a_failing_batch_fails_each_of_its_episodes():
    batcher, planner, out = Batcher(), _Doubler(), {}
    planner.fail = True
    threads = [
        threading.Thread(target=_episode, args=(batcher, planner, s, 1, out), daemon=True)
        for s in ("a", "b")
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert out == {"a": "the batch failed", "b": "the batch failed"}


def test_a_request_the_batch_cannot_take_fails_its_episodes_not_hangs_them():
    batcher, planner, out = Batcher(), _Doubler(), {}

    def episode(session: str, request) -> None:
        try:
            out[session] = batcher.ask(session, 1, request, planner)[0]
        except AttributeError as exc:
            out[session] = type(exc).__name__
        finally:
            batcher.leave(session)

    for s in ("a", "b"):
        batcher.join(s)
    threads = [
        threading.Thread(target=episode, args=("a", _Request("x")), daemon=True),
        threading.Thread(target=episode, args=("b", "no call_index"), daemon=True),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    assert out == {"a": "AttributeError", "b": "AttributeError"}


def test_asking_without_joining_is_refused():
    batcher = Batcher()
    with pytest.raises(ConfigError, match="without having joined"):
        batcher.ask("x", 1, _Request("r"), _Doubler())
    batcher.join("x")
    with pytest.raises(ConfigError, match="already in flight"):
        batcher.join("x")


@pytest.fixture(scope="module")
def jobs():
    return build_jobs([SCENE])


def _sequential(settings: WorkerSettings, jobs) -> list[dict]:
    worker = EvalWorker(settings)
    try:
        return [stable(worker.run(j)) for j in jobs]
    finally:
        worker.close()


def test_lockstep_vlm_episodes_equal_sequential(tmp_path_factory, jobs):
    """The tiny VLM: three episodes in lockstep share one planner, whose calls are answered in
    batches of up to three, and every record (metrics, termination, ...) is the sequential one."""
    card = tiny_card(tmp_path_factory, "qwen3vl")
    settings = WorkerSettings(planner=str(card), episode=EpisodeConfig(max_calls=3))
    lockstep = LockstepWorker(settings, 3)
    try:
        together = [stable(r) for r in lockstep.run_all(jobs[:4])]
    finally:
        lockstep.close()
    assert len(lockstep.planners) == 1
    assert max(len(b.sessions) for b in lockstep.batcher.history) == 3
    assert together == _sequential(settings, jobs[:4])
    assert all(r["status"] == "ok" for r in together)


@pytest.mark.slow
def test_eval_lockstep_results_jsonl_equal_sequential(jobs, tmp_path):
    """``evaluate`` with lockstep 2 (one process, two slots; the teacher, one per slot) writes the
    results.jsonl metrics of one-at-a-time evaluation."""
    records = {}
    for lockstep in (1, 2):
        out = tmp_path / f"l{lockstep}"
        outcome = evaluate(
            jobs, WorkerSettings(planner="teacher", lockstep=lockstep), out, progress=False
        )
        assert outcome.ran == len(jobs)
        records[lockstep] = {r["key"]: stable(r) for r in read_lines(out / "results.jsonl")}
    assert records[1] == records[2]
    assert all(r["status"] == "ok" and r["metrics"] for r in records[2].values())


def test_lockstep_with_ray_or_below_one_is_refused(jobs, tmp_path):
    with pytest.raises(ConfigError, match="--lockstep must be >= 1"):
        evaluate(jobs, WorkerSettings(lockstep=0), tmp_path / "a", progress=False)
    with pytest.raises(ConfigError, match="with --ray give --lockstep 1"):
        evaluate(jobs, WorkerSettings(lockstep=2), tmp_path / "b", ray="local", progress=False)
