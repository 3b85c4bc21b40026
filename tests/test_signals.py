"""Signals as flags: SIGINT / SIGTERM end ``run``, ``eval`` and ``dataset`` at a safe point with
the record kept, the exit code 128 + the signal, one line and no traceback.

The deterministic tests deliver the signal through ``tests/signal_harness.py`` from inside a
ctypes call made in the patched function (a render, the run folder's writing, the video's
encoding, an evaluation's result line): where Python's default handler turned Ctrl-C into
``ctypes.ArgumentError`` and lost the record.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from traj_vln_mj import interrupts
from traj_vln_mj.interrupts import SignalInterrupt, checkpoint, received, signal_flags

HARNESS = Path(__file__).with_name("signal_harness.py")
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _harness(tmp_path: Path, at: str, sig: str, nth: int, module: str, *args: str):
    proc = subprocess.run(
        [sys.executable, str(HARNESS), "--at", at, "--signal", sig, "--nth", str(nth), module]
        + list(args),
        capture_output=True,
        text=True,
        timeout=300,
        env=ENV,
        cwd=tmp_path,
    )
    return proc.returncode, proc.stderr


def _one_interrupted_line(err: str, name: str) -> None:
    assert "Traceback" not in err and "ArgumentError" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith(f"interrupted ({name})")]
    assert len(lines) == 1, err
    assert err.strip().splitlines()[-1] == lines[0], err


def _run_args(out: Path, *extra: str) -> tuple[str, ...]:
    return ("plain_room", "--episode", "plain_0", "--out", str(out), *extra)


# ----------------------------------------------------------------------------- the flag itself


def test_checkpoint_is_a_no_op_without_flags():
    checkpoint()
    assert received() is None


def test_a_signal_only_sets_the_flag_and_the_checkpoint_raises_it():
    before = signal.getsignal(signal.SIGTERM)
    with signal_flags():
        os.kill(os.getpid(), signal.SIGTERM)
        assert received() == signal.SIGTERM  # the handler ran and did not raise
        with pytest.raises(SignalInterrupt) as info:
            checkpoint()
        assert info.value.signum == signal.SIGTERM and info.value.name == "SIGTERM"
        assert isinstance(info.value, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGTERM) is before  # the old handler is back
    assert received() is None


def test_a_second_signal_interrupts_at_once():
    with signal_flags():
        os.kill(os.getpid(), signal.SIGINT)
        with pytest.raises(SignalInterrupt) as info:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0)  # the handler runs at the next bytecode boundary at the latest
        assert info.value.name == "SIGINT"


def test_the_flag_is_cleared_for_the_next_use():
    with signal_flags():
        os.kill(os.getpid(), signal.SIGINT)
    with signal_flags():
        assert received() is None
    assert interrupts._FLAGS.installed == 0


# ----------------------------------------------------------------------------- run


@pytest.mark.parametrize(("sig", "code"), [("SIGINT", 130), ("SIGTERM", 143)])
def test_run_signal_inside_a_render_keeps_the_record(tmp_path, sig, code):
    out = tmp_path / "run"
    rc, err = _harness(tmp_path, "render", sig, 5, "traj_vln_mj.run", *_run_args(out))
    assert rc == code, err
    _one_interrupted_line(err, sig)
    episode = json.loads((out / "episode.json").read_text())
    assert episode["termination"] == "interrupted" and episode["signal"] == sig
    assert episode["calls"] and episode["calls"][-1]["error"] == f"interrupted ({sig})"
    assert (out / "metrics.json").is_file() and (out / "map.png").is_file()


def test_run_signal_while_the_run_folder_is_written_keeps_it_whole(tmp_path):
    """The episode had ended (STOP) when the signal came inside episode.json's writing."""
    out = tmp_path / "run"
    rc, err = _harness(tmp_path, "write", "SIGINT", 1, "traj_vln_mj.run", *_run_args(out))
    assert rc == 130, err
    _one_interrupted_line(err, "SIGINT")
    episode = json.loads((out / "episode.json").read_text())
    assert episode["termination"] == "stop" and episode["signal"] == "SIGINT"
    assert json.loads((out / "metrics.json").read_text())["sr"] == 1.0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".run.tmp")]


def test_run_signal_during_video_encoding_cuts_the_video_and_writes_the_record(tmp_path):
    out = tmp_path / "run"
    rc, err = _harness(tmp_path, "video", "SIGINT", 1, "traj_vln_mj.run", *_run_args(out))
    assert rc == 130, err
    _one_interrupted_line(err, "SIGINT")
    episode = json.loads((out / "episode.json").read_text())
    assert episode["video_cut"] is True and episode["signal"] == "SIGINT"
    assert episode["termination"] == "stop"


# ----------------------------------------------------------------------------- eval, dataset


def test_eval_sigterm_at_a_result_keeps_the_finished_episodes(tmp_path):
    out = tmp_path / "eval"
    rc, err = _harness(
        tmp_path,
        "result",
        "SIGTERM",
        1,
        "traj_vln_mj.eval.__main__",
        "plain_room",
        "--planner",
        "teacher",
        "--limit",
        "3",
        "--no-progress",
        "--out",
        str(out),
    )
    assert rc == 143, err
    _one_interrupted_line(err, "SIGTERM")
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["status"] == "ok"


def test_dataset_sigint_inside_a_render_writes_the_info(tmp_path):
    out = tmp_path / "data"
    rc, err = _harness(
        tmp_path, "render", "SIGINT", 3, "traj_vln_mj.dataset", "plain_room", "--out", str(out)
    )
    assert rc == 130, err
    _one_interrupted_line(err, "SIGINT")
    info = json.loads((out / "dataset_info.json").read_text())
    assert info["signal"] == "SIGINT" and info["terminations"] == ["interrupted"]
    assert info["samples"] == 0  # the interrupted episode's samples are left out


# ----------------------------------------------------------------------------- wall clock


@pytest.mark.slow
def test_real_sigint_at_many_moments_always_keeps_the_record(tmp_path):
    """SIGINT to the CLI process as a terminal's Ctrl-C reaches it, after a different call (and
    once more at the episode's end, while its folder is written) in each repetition, until 10
    repetitions hit a running episode or 3 minutes passed. Every one keeps its record."""
    deadline = time.monotonic() + 180.0
    hits = reps = 0
    while hits < 10 and time.monotonic() < deadline:
        out = tmp_path / f"run{reps}"
        after_call = reps % 15  # plain_0 ends after call 13 (STOP): 14 is never reached
        proc = subprocess.Popen(
            [sys.executable, "-m", "traj_vln_mj.run", *_run_args(out, "--no-video")],
            stderr=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=ENV,
            cwd=tmp_path,
        )
        lines = []
        sent = False
        for line in proc.stderr:
            lines.append(line)
            if line.startswith(f"call {after_call:3d}") or line.startswith("stop:"):
                proc.send_signal(signal.SIGINT)
                sent = True
                break
        _, rest = proc.communicate(timeout=120)
        err = "".join(lines) + rest
        reps += 1
        assert (out / "episode.json").is_file(), err
        if proc.returncode == 0:  # the episode and its folder were done before the signal
            assert not sent or "Traceback" not in err
            continue
        assert proc.returncode == 130, err
        _one_interrupted_line(err, "SIGINT")
        assert json.loads((out / "episode.json").read_text())["signal"] == "SIGINT"
        hits += 1
    assert hits >= 3, f"only {hits} of {reps} repetitions hit a running episode"
