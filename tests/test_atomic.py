"""Atomic writes and JSON conversion shared by every writer of the package."""

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from traj_vln_mj import atomic


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "f.json"
    atomic.atomic_write_bytes(target, b"old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(OSError):
        atomic.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]


def test_jsonable_converts_numpy_dataclasses_paths_and_non_finite(tmp_path):
    @dataclasses.dataclass
    class D:
        a: np.ndarray
        b: float

    value = {
        "d": D(np.array([1.0, np.nan]), math.inf),
        "p": Path("/x"),
        "n": np.float32(2.5),
        "t": (np.int64(3), -np.inf),
    }
    out = atomic.jsonable(value)
    assert out == {"d": {"a": [1.0, None], "b": None}, "p": "/x", "n": 2.5, "t": [3, None]}
    path = atomic.atomic_write_json(tmp_path / "x.json", value)
    assert json.loads(path.read_text()) == out


@pytest.fixture
def umask_027():
    import os

    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def test_written_files_and_folders_follow_the_umask(tmp_path, umask_027):
    assert atomic.current_umask() == umask_027
    path = atomic.atomic_write_text(tmp_path / "a.txt", "x")
    assert path.stat().st_mode & 0o777 == 0o640  # not mkstemp's private 0600
    folder = atomic.temp_dir(tmp_path / "sub", prefix=".run.tmp-")
    assert folder.is_dir() and folder.stat().st_mode & 0o777 == 0o750  # not mkdtemp's 0700
    import os

    os.umask(0o022)
    assert atomic.atomic_write_json(tmp_path / "b.json", {}).stat().st_mode & 0o777 == 0o644


def test_a_file_a_library_writes_by_name_is_moved_into_place_whole(tmp_path, umask_027):
    target = tmp_path / "sub" / "rec.rrd"
    seen: list[Path] = []

    def save(tmp: Path) -> None:
        seen.append(tmp)
        assert tmp.parent == target.parent and tmp.name.startswith(".rec.rrd.")
        assert not target.exists()  # nothing at the final name until the write is done
        tmp.write_bytes(b"recording")

    assert atomic.atomic_write_with(target, save) == target
    assert target.read_bytes() == b"recording" and not seen[0].exists()
    assert target.stat().st_mode & 0o777 == 0o640

    def fail(tmp: Path) -> None:
        tmp.write_bytes(b"half")
        raise RuntimeError("viewer crashed")

    with pytest.raises(RuntimeError):
        atomic.atomic_write_with(target, fail)
    assert target.read_bytes() == b"recording"
    assert sorted(p.name for p in target.parent.iterdir()) == ["rec.rrd"]
