"""The optional extras: a missing one is named in one line with its install command, and the
bench scripts skip its figures with that line instead of failing half-way."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.extras import EXTRAS, missing_extra

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_an_installed_extra_is_not_missing():
    assert missing_extra("viz") is None  # .ci/run installs every extra


def test_a_missing_extra_is_named_with_its_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now fails
    line = missing_extra("viz")
    assert line is not None and "viz extra" in line and "no rerun" in line
    assert EXTRAS["viz"][1] in line and "\n" not in line


def test_an_unknown_extra_lists_the_valid_ones():
    with pytest.raises(UnknownNameError, match="physics"):
        missing_extra("gpu")  # type: ignore[arg-type]


def test_bench_twin_skips_its_figures_without_the_g1_extra():
    code = (
        "import runpy, sys; sys.modules['unitree_sdk2py'] = None; "
        f"sys.argv = ['bench_twin.py']; runpy.run_path({str(BENCH / 'bench_twin.py')!r}, "
        "run_name='__main__')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout.strip().startswith("skipped every twin figure: the g1 extra")


def test_bench_episode_skips_the_rerun_and_physics_figures_without_their_extras():
    code = (
        "import runpy, sys; sys.modules['rerun'] = None; sys.modules['onnxruntime'] = None; "
        "sys.argv = ['bench_episode.py', '--scene', 'plain_room', '--frames', '2', "
        "'--episodes', '1', '--no-response']; "
        f"runpy.run_path({str(BENCH / 'bench_episode.py')!r}, run_name='__main__')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stdout.splitlines()
    assert any(ln.startswith("real_time_factor: ") for ln in lines), lines
    assert any(ln.startswith("skipped rerun_overhead_ratio") and "viz extra" in ln for ln in lines)
    assert any(ln.startswith("skipped physics_real_time_factor") for ln in lines), lines
