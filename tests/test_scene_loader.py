"""Shipped scenes and load_scene: load, compile, render textured 640x480 frames, episodes."""

from __future__ import annotations

import json
import os
from pathlib import Path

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


# ----------------------------------------------------------------------------- real-scan use


def _house_folder(tmp_path):
    """A two-storey house PLY written y-down (a reconstruction), scene.toml without up_axis,
    and one episode on each storey (z = 0 and z = 3)."""
    import json

    from _scene_scans import in_file_frame, two_storey, write_mesh

    folder = tmp_path / "house"
    folder.mkdir()
    write_mesh(folder / "house.ply", in_file_frame(two_storey(), "-y"))
    (folder / "scene.toml").write_text(
        'name = "house"\n[mesh]\npath = "house.ply"\n[episodes]\nfile = "episodes.json"\n'
    )
    eps = []
    for k, z in enumerate((0.0, 3.0)):
        eps.append(
            {
                "episode_id": f"storey{k}",
                "scene_id": "house",
                "start_position": [3.2, 3.0, z],
                "start_rotation": [0.0, 0.0, 0.0, 1.0],
                "goals": [{"position": [5.4, 0.6, z], "radius": 0.5}],
                "instruction": {"instruction_text": "walk to the far corner"},
            }
        )
    (folder / "episodes.json").write_text(json.dumps({"up_axis": "z", "episodes": eps}))
    return folder


def test_two_storeys_each_episode_on_its_own_grid(tmp_path):
    scene = load_scene(_house_folder(tmp_path), cache_dir=tmp_path / "c")
    assert scene.placement.up_axis == "-y" and scene.placement.source == "detected"
    assert scene.storeys == pytest.approx((0.0, 3.0), abs=0.03)
    assert scene.storey == 0 and scene.floor_z == 0.0
    upper = scene.for_start(episode=scene.episodes[1])
    assert upper.storey == 1 and upper.floor_z == pytest.approx(3.0, abs=0.03)
    assert scene.for_start(episode=scene.episodes[0]) is scene
    # the two storeys' furniture differs (shifted 0.2 m in x): different grids
    assert not np.array_equal(upper.walkable.free, scene.walkable.free)
    assert upper.on_storey(1) is upper and upper.on_storey(0).walkable is scene.walkable
    assert "storey 1 of 0..1 (floor z 3.00 m)" in upper.describe()
    assert upper.info()["storey"] == 1 and upper.info()["placement"]["up_axis"] == "-y"
    with pytest.raises(Exception, match="storey 2 does not exist"):
        scene.on_storey(2)


def test_two_storeys_run_an_episode_on_each(tmp_path):
    """The teacher reaches the goal on the ground floor and on the first floor."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner

    scene = load_scene(_house_folder(tmp_path), cache_dir=tmp_path / "c")
    for ep in scene.episodes:
        on = scene.for_start(episode=ep)
        result = run_episode(on, make_planner("teacher"), EpisodeConfig(max_calls=40), episode=ep)
        assert result.metrics is not None and result.metrics.sr == 1.0, (ep.episode_id, result)


def _table_room_glb(tmp_path):
    from _scene_scans import slab_with_table_and_box, write_mesh

    return write_mesh(tmp_path / "room.glb", slab_with_table_and_box())  # z-up, no y-up node


def test_bare_z_up_glb_runs_from_the_cli_without_an_up_axis(tmp_path, capsys):
    import json

    from traj_vln_mj.run import main

    glb = _table_room_glb(tmp_path)
    out = tmp_path / "run"
    argv = [str(glb), "go to the table", "--start", "1", "1", "1.57", "--no-video"]
    rc = main([*argv, "--goal", "1.5", "3.6", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "up axis z (detected, confidence" in err and "storey 0 of 0..0" in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sr"] == 1.0
    record = json.loads((out / "episode.json").read_text())
    assert record["scene_placement"]["placement"]["up_axis"] == "z"
    assert record["scene_placement"]["placement"]["source"] == "detected"
    # a goal inside the tall closed box: free floor, but another component -> one-line error
    rc = main([*argv, "--goal", "4.0", "3.0", "--out", str(tmp_path / "run2")])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert rc == 2 and len(errors) == 1 and "unreachable from the start" in errors[0], err
    assert "Traceback" not in err and not (tmp_path / "run2").exists()


def test_grounding_skips_objects_reachable_only_from_another_component(tmp_path):
    from traj_vln_mj.errors import UnreachableGoalError
    from traj_vln_mj.grounding import ground_instruction, object_goal

    scene = load_scene(_table_room_glb(tmp_path), cache_dir=tmp_path / "c")
    grid, start = scene.walkable, (1.0, 1.0)
    table = SemanticObject("table", (1.5, 4.5, 0.4), (1.2, 0.8, 0.75))
    boxed = SemanticObject("table", (4.0, 3.0, 0.4), (0.5, 0.5, 0.75))  # inside the closed box
    assert grid.snap((4.0, 3.0)) is not None  # plain snapping would happily go inside
    chosen = ground_instruction("go to the table", [boxed, table], walkable=grid, start_xy=start)
    assert chosen == [table]
    goal = object_goal(table, grid, start_xy=start)
    assert grid.reachable(start, goal[:2]) and np.hypot(*(goal[:2] - (1.5, 4.5))) < 1.0
    with pytest.raises(UnreachableGoalError, match="cannot be reached from the start"):
        object_goal(boxed, grid, start_xy=start)
    with pytest.raises(UnreachableGoalError, match="table the instruction names"):
        ground_instruction("go to the table", [boxed], walkable=grid, start_xy=start)
    assert ground_instruction("go to the table", [boxed]) == [boxed]  # no start: as before


def test_eval_runs_each_episode_on_its_own_storey(tmp_path, monkeypatch):
    """eval builds the world of the storey each episode starts on (the teacher succeeds on both)."""
    from traj_vln_mj.eval.__main__ import main as eval_main

    monkeypatch.setenv("TRAJ_VLN_MJ_CACHE", str(tmp_path / "c"))
    folder = _house_folder(tmp_path)
    out = tmp_path / "eval"
    argv = [str(folder / "episodes.json"), "--scene", str(folder), "--planner", "teacher"]
    rc = eval_main([*argv, "--workers", "1", "--out", str(out), "--save-runs", "--no-video"])
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert rc == 0, records
    assert {r["episode_id"] for r in records} == {"storey0", "storey1"}
    assert all(r["status"] == "ok" and r["metrics"]["sr"] == 1.0 for r in records), records
    for r in records:  # each ran in the world of its own storey
        episode = json.loads((Path(r["run_dir"]) / "episode.json").read_text())
        assert episode["scene_placement"]["storey"] == int(r["episode_id"][-1]), r["episode_id"]
