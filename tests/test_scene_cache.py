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


# ----------------------------------------------------------------------------- ready caches


def _scene(tmp_path, **kw):
    from _scene_scans import slab_with_table_and_box, write_mesh

    from traj_vln_mj.scene import load_scene

    glb = tmp_path / "room.glb"
    if not glb.exists():
        write_mesh(glb, slab_with_table_and_box())
    return load_scene(glb, cache_dir=tmp_path / "c", **kw)


def _entries(tmp_path, ns):
    d = tmp_path / "c" / ns
    return sorted(p for p in d.iterdir() if not p.name.startswith(".")) if d.is_dir() else []


def test_walkable_grid_is_cached_keyed_and_rebuilt_when_corrupt(tmp_path, monkeypatch):
    from traj_vln_mj.scene import loader
    from traj_vln_mj.scene.walkable import WalkableParams

    first = _scene(tmp_path)
    assert len(_entries(tmp_path, "walkable")) == 1

    def no_build(*a, **k):
        raise AssertionError("the grid should come from the cache")

    with monkeypatch.context() as m:
        m.setattr(loader, "build_walkable", no_build)
        cached = _scene(tmp_path)
    np.testing.assert_array_equal(cached.walkable.free, first.walkable.free)
    np.testing.assert_array_equal(cached.walkable.origin, first.walkable.origin)
    assert cached.walkable.resolution == first.walkable.resolution
    # other grid parameters: another entry
    wider = _scene(tmp_path, walkable=WalkableParams(robot_radius=0.4))
    assert len(_entries(tmp_path, "walkable")) == 2
    assert wider.walkable.free.sum() < first.walkable.free.sum()
    # a corrupt entry is dropped and rebuilt
    for entry in _entries(tmp_path, "walkable"):
        (entry / "grid.npz").write_bytes(b"garbage")
    again = _scene(tmp_path)
    np.testing.assert_array_equal(again.walkable.free, first.walkable.free)
    assert loader.WalkableGrid.load(_grid_file(tmp_path, again)).free.shape == first.walkable.shape


def _grid_file(tmp_path, scene):
    from traj_vln_mj.scene.loader import grid_cache_key

    key = grid_cache_key(scene.mesh.key, scene.floor_z, scene.walkable_params)
    return tmp_path / "c" / "walkable" / key / "grid.npz"


def test_compiled_model_is_cached_keyed_by_robot_mounts_and_plant(tmp_path):
    import mujoco

    from traj_vln_mj.robot import DEFAULT_ROBOT_XML, load_mounts
    from traj_vln_mj.scene.cache_model import cached_model
    from traj_vln_mj.world import compile_with_robot

    scene = _scene(tmp_path)
    mounts = load_mounts()
    builds = []

    def build(xml=None, m=mounts):
        builds.append(1)
        return compile_with_robot(scene.make_spec(), m, robot_xml=xml)

    fresh = cached_model(scene, mounts, build)
    cached = cached_model(scene, mounts, build)
    assert len(builds) == 1 and len(_entries(tmp_path, "model")) == 1
    for attr in ("ngeom", "nbody", "ncam", "nmeshface", "ntexdata"):
        assert getattr(cached, attr) == getattr(fresh, attr)
    assert cached.vis.map.znear == fresh.vis.map.znear
    np.testing.assert_array_equal(cached.mesh_vert, fresh.mesh_vert)
    d1, d2 = mujoco.MjData(fresh), mujoco.MjData(cached)
    mujoco.mj_forward(fresh, d1)
    mujoco.mj_forward(cached, d2)
    np.testing.assert_allclose(d1.cam_xpos, d2.cam_xpos)
    # the plant kind, the mounts and the robot MJCF's bytes are in the key
    cached_model(scene, mounts, build, variant="other")
    assert len(builds) == 2
    moved = {k: v for k, v in mounts.items()}
    head = mounts["head"]
    t = head.parent_T_camlink.copy()
    t[2, 3] += 0.01
    moved["head"] = type(head)(**{**head.__dict__, "parent_T_camlink": t})
    cached_model(scene, moved, lambda: build(m=moved))
    assert len(builds) == 3
    xml = tmp_path / "g1.xml"
    xml.write_text(DEFAULT_ROBOT_XML.read_text() + "\n<!-- edited -->\n")
    cached_model(scene, mounts, lambda: build(xml), robot_xml=xml)
    assert len(builds) == 4
    cached_model(scene, mounts, lambda: build(xml), robot_xml=xml)
    assert len(builds) == 4
    # a corrupt model file is rebuilt
    for entry in _entries(tmp_path, "model"):
        (entry / "model.mjb").write_bytes(b"garbage")
    again = cached_model(scene, mounts, build)
    assert len(builds) == 5 and again.ngeom == fresh.ngeom
    cached_model(scene, mounts, build)
    assert len(builds) == 5


def test_hand_made_scene_without_a_content_key_is_compiled_every_time():
    from traj_vln_mj.scene.cache_model import cached_model

    class Bare:
        pass

    calls = []
    assert cached_model(Bare(), {}, lambda: calls.append(1) or "model") == "model"
    assert cached_model(Bare(), {}, lambda: calls.append(1) or "model") == "model"
    assert len(calls) == 2


def test_build_world_compiles_a_scene_once_then_loads_it(tmp_path, monkeypatch):
    """The second world of the same scene comes from the model cache: no compile, same render."""
    from traj_vln_mj import world as world_mod

    scene = _scene(tmp_path)
    real = world_mod.compile_with_robot
    calls = []
    monkeypatch.setattr(
        world_mod, "compile_with_robot", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    frames = []
    for _ in range(2):
        w = world_mod.build_world(scene)
        try:
            w.plant.reset(np.asarray(scene.default_start, float))
            frames.append(w.sensors.render(w.data, "head", depth=True))
        finally:
            w.close()
    assert len(calls) == 1
    a, b = frames
    assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).mean() < 1.0
    np.testing.assert_allclose(np.nan_to_num(a.depth), np.nan_to_num(b.depth), atol=1e-3)
    np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-9)
