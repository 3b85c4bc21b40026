"""The guard suite on 2 episodes (bench/guard_suite.py: the response plant with the guard on and
off, the physics plant with it off, a profile sweep of 2), and ``eval --profile-sweep 2``: its
table, its summary.png panel, and a resume after an interruption that repeats no job."""

from __future__ import annotations

import importlib.util
import io
import json
from contextlib import redirect_stdout
from pathlib import Path

import cv2
import pytest

ROOT = Path(__file__).resolve().parents[1]
PROFILES = 2


def _bench():
    spec = importlib.util.spec_from_file_location("guard_suite", ROOT / "bench" / "guard_suite.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory) -> Path:
    raw = json.loads((ROOT / "scenes" / "plain_room" / "episodes.json").read_text())
    raw["episodes"] = raw["episodes"][:2]
    path = tmp_path_factory.mktemp("episodes") / "two.json"
    path.write_text(json.dumps(raw))
    return path


@pytest.fixture(scope="module")
def suite(two_episodes, tmp_path_factory):
    pytest.importorskip("onnxruntime")
    from traj_vln_mj.control.locomotion import LocomotionPolicyError, require_policy

    try:
        require_policy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    out = tmp_path_factory.mktemp("suite")
    argv = ["--episodes", str(two_episodes), "--max-episodes", "2", "--profiles", str(PROFILES)]
    argv.append("--skip-baseline")
    buf = io.StringIO()
    with redirect_stdout(buf):
        code = _bench().main([*argv, "--out", str(out)])
    return code, buf.getvalue(), out


def _figures(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        name, sep, value = line.partition(": ")
        if sep and not name.startswith("#") and " " not in name:
            out[name] = float(value)
    return out


def test_the_suite_prints_its_figures_and_targets(suite):
    code, text, _ = suite
    figures = _figures(text)
    assert code == 0
    for run in ("response_guard_off", "physics_guard_off"):
        assert figures[f"{run}_episodes"] == 2
        assert 0.0 <= figures[f"{run}_sr"] <= 1.0
    assert figures["sweep_runs"] == 2 * PROFILES and figures["sweep_profiles"] == PROFILES
    assert 0.0 <= figures["sweep_worst_profile_sr"] <= figures["sweep_mean_sr"] <= 1.0
    for target in ("response_guard_off_sr", "physics_guard_off_sr", "sweep_worst_profile_sr"):
        assert f"target {target} >= " in text


def test_the_profile_sweep_gives_its_table_and_summary_panel(suite):
    _, text, out = suite
    table = [line[2:] for line in text.splitlines() if line.startswith("# plain_room  ")]
    assert any("plain_0" in row and f"  {PROFILES}  " in row for row in table)
    assert any("plain_1" in row for row in table) and any("(scene)" in row for row in table)
    assert "worst-profile SR" in text
    sweep = cv2.imread(str(out / "sweep" / "summary.png"))
    plain = cv2.imread(str(out / "response_guard_off" / "summary.png"))
    assert sweep.shape[1] == plain.shape[1] and sweep.shape[0] > plain.shape[0] + 200
    keys = sorted(json.loads(line)["key"] for line in (out / "sweep" / "results.jsonl").open())
    assert keys == [f"plain_room/plain_{e}/w1/p{p}" for e in (0, 1) for p in range(PROFILES)]


def test_the_profile_sweep_resumes_after_an_interruption_without_repeating_a_job(
    suite, two_episodes, capsys
):
    """The last result lost and a line torn mid-write (a crash during the 4th job): the rerun
    runs that one job only, and every key is there once."""
    from traj_vln_mj.eval.__main__ import main as eval_main

    _, _, out = suite
    results = out / "sweep" / "results.jsonl"
    lines = results.read_text().splitlines(keepends=True)
    results.write_text("".join(lines[:-1]) + lines[-1][:25])
    argv = [str(two_episodes), "--out", str(out / "sweep"), "--no-progress", "--plant"]
    argv += ["response", "--profile-sweep", str(PROFILES)]
    assert eval_main(argv) == 0
    assert "ran 1, skipped 3 already finished" in capsys.readouterr().err
    keys = [json.loads(line)["key"] for line in results.read_text().splitlines()]
    assert len(keys) == 2 * PROFILES == len(set(keys))


def test_a_profile_sweep_needs_the_response_plant(two_episodes, tmp_path, capsys):
    from traj_vln_mj.eval.__main__ import main as eval_main

    argv = [str(two_episodes), "--out", str(tmp_path), "--profile-sweep", "2"]
    assert eval_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: --profile-sweep draws response profiles: use it with --plant "
        "response, not kinematic"
    ]
    assert not any(tmp_path.iterdir())
