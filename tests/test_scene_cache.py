"""Content-hashed cache: hits make the second import fast, and writes are atomic."""

from __future__ import annotations

import numpy as np
import pytest
from _scene_fixtures import quadrant_texture, room_mesh, textured, write_glb

from traj_vln_mj.scene import cache as cache_mod
from traj_vln_mj.scene import mesh_import
from traj_vln_mj.scene.mesh_import import import_mesh


def test_cache_hit_returns_same_parts(tmp_path):
    glb = write_glb(tmp_path / "r.glb", textured(room_mesh(), quadrant_texture()))
    cold = import_mesh(glb, cache_dir=tmp_path / "c")
    warm = import_mesh(glb, cache_dir=tmp_path / "c")
    assert not cold.from_cache and warm.from_cache and warm.key == cold.key
    for a, b in zip(cold.parts, warm.parts, strict=True):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)
        np.testing.assert_array_equal(a.texture, b.texture)


def test_env_var_sets_cache_root(tmp_path, monkeypatch):
    monkeypatch.setenv(cache_mod.CACHE_ENV, str(tmp_path / "envcache"))
    assert cache_mod.cache_root() == tmp_path / "envcache"
    monkeypatch.delenv(cache_mod.CACHE_ENV)
    assert cache_mod.cache_root().name == "traj_vln_mj"


def test_options_change_the_key(tmp_path):
    glb = write_glb(tmp_path / "r.glb", room_mesh())
    a = import_mesh(glb, cache_dir=tmp_path / "c")
    b = import_mesh(glb, mesh_import.ImportOptions(scale=2.0), cache_dir=tmp_path / "c")
    assert a.key != b.key


def test_crash_mid_write_leaves_no_entry(tmp_path, monkeypatch):
    glb = write_glb(tmp_path / "r.glb", textured(room_mesh(), quadrant_texture()))
    root = tmp_path / "c"
    real_save = mesh_import._save_parts

    def crashing_save(dirpath, *args):
        real_save(dirpath, *args)  # files written ...
        raise KeyboardInterrupt("simulated crash before the entry is committed")

    monkeypatch.setattr(mesh_import, "_save_parts", crashing_save)
    with pytest.raises(KeyboardInterrupt):
        import_mesh(glb, cache_dir=root)
    ns = root / "mesh"
    assert [p for p in ns.iterdir()] == []  # neither an entry nor a temp dir
    monkeypatch.setattr(mesh_import, "_save_parts", real_save)
    ok = import_mesh(glb, cache_dir=root)
    assert not ok.from_cache and import_mesh(glb, cache_dir=root).from_cache


def test_half_written_dir_without_mark_is_ignored(tmp_path):
    root = tmp_path / "c"
    (root / "ns" / "key").mkdir(parents=True)
    (root / "ns" / "key" / "manifest.json").write_text("{")  # killed process leftovers
    assert cache_mod.lookup(root, "ns", "key") is None
    entry = cache_mod.write_entry(root, "ns", "key", lambda d: (d / "x").write_text("1"))
    assert cache_mod.lookup(root, "ns", "key") == entry and (entry / "x").read_text() == "1"


def test_corrupt_complete_entry_is_rebuilt(tmp_path):
    glb = write_glb(tmp_path / "r.glb", room_mesh())
    first = import_mesh(glb, cache_dir=tmp_path / "c")
    entry = cache_mod.lookup(tmp_path / "c", "mesh", first.key)
    (entry / "parts.npy.npz").write_bytes(b"garbage")
    again = import_mesh(glb, cache_dir=tmp_path / "c")
    assert not again.from_cache and again.n_faces == first.n_faces
    assert import_mesh(glb, cache_dir=tmp_path / "c").from_cache
