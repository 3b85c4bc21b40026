"""The results JSONL: one atomic line per record, torn tails tolerated and repaired."""

from __future__ import annotations

import json
import multiprocessing as mp

import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.results import ResultsFile, encode_line, read_results


def _rec(key: str, **extra) -> dict:
    return {"key": key, "status": "ok", **extra}


def test_append_and_read(tmp_path):
    f = ResultsFile(tmp_path / "r.jsonl")
    f.append(_rec("a", metrics={"ne": float("nan"), "sr": 1.0}))
    f.append(_rec("b"))
    recs = list(f.iter_records())
    assert [r["key"] for r in recs] == ["a", "b"]
    assert recs[0]["metrics"]["ne"] is None  # strict JSON: NaN written as null
    assert (tmp_path / "r.jsonl").read_bytes().count(b"\n") == 2


def test_later_line_of_a_key_wins(tmp_path):
    f = ResultsFile(tmp_path / "r.jsonl")
    f.append(_rec("a", status="error"))
    f.append(_rec("a", status="ok"))
    assert f.latest()["a"]["status"] == "ok"
    assert [r["status"] for r in read_results(tmp_path / "r.jsonl")] == ["ok"]


def test_torn_last_line_is_skipped_then_repaired(tmp_path):
    path = tmp_path / "r.jsonl"
    f = ResultsFile(path)
    f.append(_rec("a"))
    line = encode_line(_rec("b"))
    with path.open("ab") as fh:
        fh.write(line[: len(line) // 2])  # a crash in the middle of a write
    assert [r["key"] for r in f.iter_records()] == ["a"]
    assert f.repair() == len(line) // 2
    f.append(_rec("c"))
    assert [r["key"] for r in f.iter_records()] == ["a", "c"]
    assert f.repair() == 0


def test_complete_json_without_newline_is_read(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps(_rec("a")))
    assert [r["key"] for r in ResultsFile(path).iter_records()] == ["a"]


def test_corrupt_middle_line_warns_and_is_skipped(tmp_path):
    path = tmp_path / "r.jsonl"
    path.write_bytes(encode_line(_rec("a")) + b"{not json\n" + encode_line(_rec("b")))
    with pytest.warns(UserWarning, match=":2: skipping a corrupt result line"):
        keys = [r["key"] for r in ResultsFile(path).iter_records()]
    assert keys == ["a", "b"]


def _writer(path: str, tag: int, count: int) -> None:
    f = ResultsFile(path)
    for i in range(count):
        f.append(_rec(f"{tag}-{i}", pad="x" * 20000))  # far above PIPE_BUF


def test_concurrent_writers_never_interleave(tmp_path):
    path = tmp_path / "r.jsonl"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(str(path), t, 40)) for t in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    lines = path.read_bytes().splitlines()
    assert len(lines) == 120
    assert {json.loads(line)["key"] for line in lines} == {
        f"{t}-{i}" for t in range(3) for i in range(40)
    }


def test_read_results_of_a_folder_without_results(tmp_path):
    with pytest.raises(ConfigError, match="no results at"):
        read_results(tmp_path)
