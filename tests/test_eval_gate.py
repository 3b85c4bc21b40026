"""The eval CI gate (--min-sr ... --max-ne), its exit codes, camera flags and the folder lock."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.__main__ import main
from traj_vln_mj.eval.thresholds import Thresholds, check_thresholds, gated_value
from traj_vln_mj.outcomes import EvalExit

REPO = Path(__file__).resolve().parents[1]


def _rec(status="ok", wpc=1, geodesic=None, **metrics):
    return {
        "status": status,
        "waypoints_per_call": wpc,
        "metrics": metrics if status == "ok" else None,
        "start_geodesic_m": geodesic,
    }


def test_failed_episodes_count_as_failures():
    ok = _rec(sr=1.0, ndtw=0.95, spl=0.8, ne=0.5)
    failed = _rec("error", geodesic=4.0)
    crashed = _rec("crashed")
    assert [gated_value(failed, m) for m in ("sr", "ndtw", "spl", "ne")] == [0, 0, 0, 4.0]
    assert gated_value(crashed, "ne") == math.inf  # no start geodesic known
    gate = Thresholds(min_sr=0.6, min_ndtw=0.6, min_spl=0.5, max_ne=3.0)
    assert check_thresholds([ok, ok, ok, ok, ok], gate) == []
    misses = {m.metric: m for m in check_thresholds([ok, ok, failed], gate)}
    # SR = 2/3 passes 0.6; nDTW 1.9/3 = 0.633 passes; SPL 1.6/3 = 0.533 passes; NE 5/3 passes
    assert misses == {}
    misses = {m.metric: m for m in check_thresholds([ok, failed], gate)}
    assert set(misses) == {"sr", "ndtw", "spl"}  # NE (0.5 + 4) / 2 = 2.25 <= 3
    assert misses["sr"].value == pytest.approx(0.5) and misses["sr"].by == pytest.approx(0.1)
    assert misses["ndtw"].by == pytest.approx(0.6 - 0.475)
    text = misses["sr"].describe()
    assert "SR 0.500 < --min-sr 0.6 (short by 0.100" in text and "1 failed" in text
    (ne,) = check_thresholds([ok, crashed], Thresholds(max_ne=3.0))
    assert ne.value == math.inf and "over by inf m" in ne.describe()


def test_thresholds_are_judged_per_waypoints_setting_and_never_pass_on_nothing():
    good, bad = _rec(wpc=1, sr=1.0), _rec(wpc=4, sr=0.0)
    (miss,) = check_thresholds([good, bad], Thresholds(min_sr=0.5))
    assert miss.waypoints_per_call == 4
    (empty,) = check_thresholds([], Thresholds(min_sr=0.5))
    assert empty.episodes == 0


def test_bad_thresholds_are_bad_input(capsys):
    with pytest.raises(ConfigError, match="fraction"):
        Thresholds(min_sr=80)
    assert main(["plain_room", "--out", "/nonexistent/x", "--max-ne", "-1"]) == EvalExit.BAD_INPUT
    assert "--max-ne -1: expected metres" in capsys.readouterr().err


def test_bad_believed_mounts_are_refused_before_any_worker(tmp_path, capsys):
    bad = tmp_path / "believed.toml"
    text = (REPO / "assets/g1/mounts.toml").read_text()
    bad.write_text(text.replace('parent = "torso_link"', 'parent = "torso_lnk"', 1))
    out = tmp_path / "out"
    rc = main(["plain_room", "--out", str(out), "--believed-mounts", str(bad), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EvalExit.BAD_INPUT and len(err) == 1
    assert "cameras.head.parent: unknown body 'torso_lnk'" in err[0]
    assert not out.exists()  # nothing started, nothing written
    rc = main(["plain_room", "--out", str(out), "--robot-xml", str(tmp_path / "no.xml")])
    assert rc == EvalExit.BAD_INPUT and "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_typo_at_start_does_not_lock_the_folder_then_the_gate(tmp_path, capsys):
    out = tmp_path / "out"
    args = ["plain_room", "--out", str(out), "--no-progress", "--limit"]
    assert main([*args, "2", "--planner", "teachr"]) == EvalExit.BAD_INPUT
    assert "unknown planner 'teachr'" in capsys.readouterr().err
    assert not (out / "run.json").exists()
    assert main([*args, "2", "--planner", "http://127.0.0.1:9"]) == EvalExit.BAD_INPUT  # no server
    assert "cannot reach planner server" in capsys.readouterr().err
    assert not (out / "run.json").exists()
    # the corrected rerun (other settings too) into the same folder is accepted
    assert main([*args, "2", "--seed", "5"]) == EvalExit.OK
    assert json.loads((out / "run.json").read_text())["identity"]["seed"] == 5
    capsys.readouterr()
    args += ["0"]  # from here on: run nothing more, judge the two stored results
    # the teacher meets a realistic bar...
    assert main([*args, "--seed", "5", "--min-sr", "0.8", "--min-ndtw", "0.6"]) == EvalExit.OK
    assert "thresholds met" in capsys.readouterr().err
    # ...and misses an impossible one, naming each metric and by how much
    rc = main([*args, "--seed", "5", "--min-sr", "0.5", "--min-spl", "1.0", "--max-ne", "0.0"])
    err = capsys.readouterr().err
    assert rc == EvalExit.THRESHOLD_MISSED
    missed = re.findall(r"threshold missed: (\w+) ", err)
    assert missed == ["SPL", "NE"], err
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    ne = sum(r["metrics"]["ne"] for r in lines) / len(lines)
    assert f"NE {ne:.3f} m > --max-ne 0 m (over by {ne:.3f} m; 2 episodes" in err


@pytest.mark.slow
def test_believed_mounts_reach_the_workers_episodes(tmp_path):
    """The same episode with a believed pitch error ends elsewhere than with the true mounts."""
    from traj_vln_mj.episode import EpisodeConfig
    from traj_vln_mj.eval.jobs import build_jobs
    from traj_vln_mj.eval.worker import EvalWorker, WorkerSettings
    from traj_vln_mj.extrinsics.mount_edit import perturbed_mounts
    from traj_vln_mj.robot import load_mounts

    job = build_jobs(["plain_room"])[0]
    wrong = perturbed_mounts(load_mounts(), "head", pitch=math.radians(4), z=0.06)
    ne = {}
    for name, believed in (("right", None), ("wrong", wrong)):
        settings = WorkerSettings(episode=EpisodeConfig(max_calls=3), believed_mounts=believed)
        worker = EvalWorker(settings)
        try:
            record = worker.run(job)
        finally:
            worker.close()
        assert record["status"] == "ok", record["error"]
        ne[name] = record["metrics"]["ne"]
    assert abs(ne["right"] - ne["wrong"]) > 0.01


def _ci_snippet() -> str:
    text = (REPO / "docs/eval.md").read_text()
    section = text[text.index("## CI off-screen episode tests") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_the_docs_ci_example_runs(tmp_path, monkeypatch):
    """docs/eval.md's pytest example, executed as written, on plain_room with a 1-episode limit."""
    monkeypatch.chdir(REPO)
    monkeypatch.setenv("TRAJ_VLN_PLANNER", "teacher")
    monkeypatch.setenv("TRAJ_VLN_EVAL_LIMIT", "1")
    namespace: dict = {"__name__": "ci_example"}
    exec(compile(_ci_snippet(), "docs/eval.md", "exec"), namespace)
    tests = [v for k, v in namespace.items() if k.startswith("test_") and callable(v)]
    assert len(tests) == 1
    tests[0](tmp_path)
    assert len((tmp_path / "eval" / "results.jsonl").read_text().splitlines()) == 1


def test_only_a_folder_with_results_refuses_other_settings(tmp_path):
    from traj_vln_mj.eval.runner import check_manifest, write_manifest

    write_manifest(tmp_path, {"planner": "teachr"})  # left by a run that failed at start
    assert check_manifest(tmp_path, {"planner": "teacher"}, has_results=False) is False
    with pytest.raises(ConfigError, match="planner: stored 'teachr', now 'teacher'"):
        check_manifest(tmp_path, {"planner": "teacher"}, has_results=True)
    assert check_manifest(tmp_path, {"planner": "teachr"}, has_results=True) is True
