"""Shipped scenes and load_scene: load, compile, render textured 640x480 frames, episodes."""

from __future__ import annotations

import os

import mujoco
import numpy as np
import pytest
from _scene_fixtures import quadrant_texture, room_mesh, textured, write_glb

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.scene import Scene, SemanticObject, list_scenes, load_scene
from traj_vln_mj.scene.errors import SceneFileNotFoundError, UnsupportedFormatError

os.environ.setdefault("MUJOCO_GL", "egl")
SHIPPED = ["plain_room", "apartment_1", "apartment_2", "apartment_3"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("scene_cache")


def test_list_scenes():
    assert set(SHIPPED) <= set(list_scenes())


def _camera_render(scene: Scene, x: float, y: float, yaw: float) -> np.ndarray:
    spec = scene.make_spec()
    c, s = np.cos(yaw), np.sin(yaw)
    spec.worldbody.add_camera(
        name="eye", pos=[x, y, 1.25], xyaxes=[s, -c, 0, -0.3 * -c, -0.3 * -s, 1], fovy=55
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 480, 640) as r:
        r.update_scene(data, "eye")
        return r.render()


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scene_loads_compiles_renders(name, cache_dir):
    scene = load_scene(name, cache_dir=cache_dir)
    assert scene.name == name and scene.floor_z == pytest.approx(0.0, abs=0.02)
    assert scene.mesh.n_faces < 200_000
    assert all(max(p.texture.shape[:2]) <= 512 for p in scene.mesh.parts if p.texture is not None)
    assert scene.walkable.is_free(scene.default_start[:2])
    assert len(scene.episodes) >= 5
    assert all(isinstance(o, SemanticObject) for o in scene.objects) and scene.objects
    spec_a, spec_b = scene.make_spec(), scene.make_spec()
    assert spec_a is not spec_b
    model = spec_a.compile()
    floor = model.geom("floor")
    assert floor.contype[0] == 1
    visual = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    assert visual and all(
        model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 for g in visual
    )
    img = _camera_render(scene, *scene.default_start)
    assert img.shape == (480, 640, 3)
    gray = img.mean(axis=2)
    assert gray.std() > 20  # textured, lit, not a flat colour
    # texture detail: local variation inside 16x16 blocks, not only edges between flat areas
    blocks = gray[:480, :640].reshape(30, 16, 40, 16).std(axis=(1, 3))
    assert np.median(blocks) > 2.0


@pytest.mark.parametrize("name", SHIPPED[1:])
def test_apartment_semantics(name, cache_dir):
    scene = load_scene(name, cache_dir=cache_dir)
    labels = {o.label for o in scene.objects}
    assert {"sofa", "kitchen counter", "bed", "plant", "rug", "front door"} <= labels
    rooms = {r.name for r in scene.rooms}
    assert {"living room", "kitchen", "hallway", "bedroom"} <= rooms
    assert all(o.room in rooms for o in scene.objects)
    for ep in scene.episodes:
        assert ep.scene_id == name
        assert np.isfinite(scene.walkable.geodesic_distance(ep.start[:2], ep.goal[:2]))
        assert ep.reference_path.shape[1] == 3
        np.testing.assert_allclose(ep.reference_path[-1, :2], ep.goal[:2], atol=1e-6)
        words = ep.instruction.lower()
        assert any(r in words for r in rooms) or any(lb in words for lb in labels)


def test_bare_mesh_with_overrides(tmp_path, cache_dir):
    glb = write_glb(tmp_path / "room.glb", textured(room_mesh(5.0), quadrant_texture()))
    scene = load_scene(glb, cache_dir=cache_dir)
    assert scene.name == "room" and scene.walkable.is_free((1.0, 1.0))
    np.testing.assert_allclose(scene.mesh.bounds()[1], [5, 5, 2.5], atol=1e-5)
    # read as z-up (override), the room stands on its side: 5 m tall
    tilted = load_scene(glb, up_axis="z", cache_dir=cache_dir)
    assert np.ptp(tilted.mesh.bounds()[:, 2]) == pytest.approx(5.0, abs=1e-5)
    big = load_scene(glb, scale=2.0, cache_dir=cache_dir)
    assert big.walkable.is_free((8.0, 8.0))


def test_bad_sources(tmp_path):
    with pytest.raises(UnknownNameError, match="apartment_1"):
        load_scene("no_such_scene")
    with pytest.raises(SceneFileNotFoundError):
        load_scene(tmp_path / "missing.obj")
    weird = tmp_path / "scene.fbx"
    weird.write_text("x")
    with pytest.raises(UnsupportedFormatError, match="glb"):
        load_scene(weird)
