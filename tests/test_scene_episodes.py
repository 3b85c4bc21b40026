"""Episodes: our JSON, Habitat y-up conversion round trip, real VLN-CE .json.gz, validation."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest
from _scene_fixtures import quadrant_texture, room_mesh, textured, write_glb

from traj_vln_mj.errors import EpisodeError
from traj_vln_mj.scene import load_episodes, load_scene, save_episodes
from traj_vln_mj.scene.authoring import episodes_from_specs
from traj_vln_mj.scene.episodes import (
    MIN_SHIPPED_GEODESIC,
    Episode,
    ShortEpisodeError,
    habitat_quat_to_yaw,
    habitat_to_world,
    make_episode,
    world_to_habitat,
    yaw_to_habitat_quat,
)
from traj_vln_mj.scene.errors import EpisodeFormatError, StartPoseError, UnreachableGoalError


def test_habitat_position_and_yaw_conventions():
    np.testing.assert_allclose(habitat_to_world([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])
    np.testing.assert_allclose(world_to_habitat(habitat_to_world([1.0, 2.0, 3.0])), [1, 2, 3])
    # identity rotation: habitat agent looks along -z_h -> our +y -> yaw = +pi/2
    assert habitat_quat_to_yaw([0, 0, 0, 1]) == pytest.approx(math.pi / 2)
    th = 0.7  # rotation about habitat +y by th -> yaw = th + pi/2
    assert habitat_quat_to_yaw([0, math.sin(th / 2), 0, math.cos(th / 2)]) == pytest.approx(
        th + math.pi / 2
    )
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        got = habitat_quat_to_yaw(yaw_to_habitat_quat(yaw))
        assert math.cos(got - yaw) == pytest.approx(1.0)


@pytest.fixture(scope="module")
def room_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("scan")
    (d / "mp3d" / "roomscan").mkdir(parents=True)
    glb = write_glb(
        d / "mp3d" / "roomscan" / "roomscan.glb", textured(room_mesh(6.0), quadrant_texture())
    )
    return d, load_scene(glb, cache_dir=d / "cache")


def test_our_json_round_trip(room_scene, tmp_path):
    _, scene = room_scene
    ep = make_episode(scene.walkable, "e0", scene.name, "walk around the box", (1, 1), 0.3, (5, 5))
    assert ep.reference_path.shape[1] == 3 and np.all(ep.reference_path[:, 2] == 0)
    assert ep.geodesic_distance > math.dist((1, 1), (5, 5))  # box in the middle
    path = tmp_path / "eps.json"
    save_episodes(path, [ep])
    doc = json.loads(path.read_text())
    assert doc["up_axis"] == "z" and doc["episodes"][0]["instruction"]["instruction_text"]
    (back,) = load_episodes(path, scene)
    np.testing.assert_allclose(back.start, ep.start)
    np.testing.assert_allclose(back.goal, ep.goal)
    np.testing.assert_allclose(back.reference_path, ep.reference_path, atol=1e-4)
    assert back.start_yaw == pytest.approx(0.3)
    assert back.geodesic_distance == pytest.approx(ep.geodesic_distance, abs=1e-6)


def test_real_vlnce_gz_loads_scene_and_episode(room_scene, tmp_path):
    """Write a VLN-CE R2R-style file (y-up, no up_axis field) and load scene + episode from it."""
    root, _ = room_scene
    start_w, goal_w = np.array([1.0, 1.0, 0.0]), np.array([5.0, 4.5, 0.0])
    yaw = 0.25
    ref_w = np.array([start_w, [1.0, 4.5, 0.0], goal_w])
    doc = {
        "episodes": [
            {
                "episode_id": 7,
                "trajectory_id": 41,
                "scene_id": "mp3d/roomscan/roomscan.glb",
                "start_position": world_to_habitat(start_w).tolist(),
                "start_rotation": yaw_to_habitat_quat(yaw),
                "info": {"geodesic_distance": 7.5},
                "goals": [{"position": world_to_habitat(goal_w).tolist(), "radius": 3.0}],
                "instruction": {
                    "instruction_text": "Walk past the box and stop in the corner.",
                    "instruction_tokens": [1, 2, 3],
                },
                "reference_path": world_to_habitat(ref_w).tolist(),
            }
        ],
        "instruction_vocab": {"word_list": ["walk", "past"]},
    }
    gz = tmp_path / "val_unseen.json.gz"
    with gzip.open(gz, "wt") as f:
        json.dump(doc, f)
    (ep0,) = load_episodes(gz)
    scene = load_scene(root / ep0.scene_id, episodes=gz, cache_dir=root / "cache")
    (ep,) = scene.episodes
    assert isinstance(ep, Episode) and ep.episode_id == "7" and ep.trajectory_id == "41"
    np.testing.assert_allclose(ep.start, start_w, atol=1e-9)
    np.testing.assert_allclose(ep.goal, goal_w, atol=1e-9)
    np.testing.assert_allclose(ep.reference_path, ref_w, atol=1e-9)
    assert ep.start_yaw == pytest.approx(yaw)
    assert ep.goal_radius == 3.0 and ep.geodesic_distance == 7.5
    # and back out again in VLN-CE convention
    out = tmp_path / "again.json.gz"
    save_episodes(out, scene.episodes, up_axis="y")
    (again,) = load_episodes(out, scene)
    np.testing.assert_allclose(again.start, start_w, atol=1e-4)
    assert again.start_yaw == pytest.approx(yaw, abs=1e-5)


def _write(tmp_path, start, goal, name="bad.json"):
    ep = {
        "episode_id": "b",
        "scene_id": "x",
        "start_position": list(start),
        "start_rotation": [0, 0, 0, 1],
        "goals": [{"position": list(goal), "radius": 3.0}],
        "instruction": {"instruction_text": "go"},
    }
    p = tmp_path / name
    p.write_text(json.dumps({"up_axis": "z", "episodes": [ep]}))
    return p


def test_start_in_furniture_outside_floor_and_unreachable(room_scene, tmp_path):
    _, scene = room_scene
    with pytest.raises(StartPoseError, match="start .* too close to walls/furniture"):
        load_episodes(_write(tmp_path, (3.0, 3.0, 0), (1, 1, 0)), scene)  # box centre
    with pytest.raises(StartPoseError, match="outside the walkable floor"):
        load_episodes(_write(tmp_path, (9.0, 9.0, 0), (1, 1, 0)), scene)
    with pytest.raises(StartPoseError, match="goal"):
        load_episodes(_write(tmp_path, (1, 1, 0), (3.0, 3.1, 0)), scene)
    assert issubclass(StartPoseError, EpisodeError)


def test_unreachable_goal(tmp_path):
    import trimesh

    m = room_mesh(6.0, box=False)
    wall = trimesh.creation.box(
        (0.1, 6.0, 2.0), trimesh.transformations.translation_matrix((3, 3, 1))
    )
    stl = tmp_path / "split.stl"
    stl.write_bytes(trimesh.util.concatenate([m, wall]).export(file_type="stl"))
    scene = load_scene(stl, cache_dir=tmp_path / "cache")
    with pytest.raises(UnreachableGoalError, match="cannot be reached"):
        load_episodes(_write(tmp_path, (1, 3, 0), (5, 3, 0)), scene)


def test_malformed_files(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"episodes": [{"episode_id": "a"}]}))
    with pytest.raises(EpisodeFormatError, match="start_position"):
        load_episodes(p)
    p.write_text(json.dumps({"up_axis": "w", "episodes": []}))
    with pytest.raises(EpisodeFormatError, match="valid: z, y"):
        load_episodes(p)
    p.write_text("{not json")
    with pytest.raises(EpisodeFormatError, match="JSON"):
        load_episodes(p)
    with pytest.raises(EpisodeError, match="not found"):
        load_episodes(tmp_path / "missing.json.gz")


SHIPPED_SCENES = ("plain_room", "apartment_1", "apartment_2", "apartment_3")


@pytest.mark.parametrize("name", SHIPPED_SCENES)
def test_every_shipped_episode_is_at_least_5m_geodesic_and_authored(name):
    """Each shipped episode: start-goal geodesic (fast marching on the walkable grid) >= 5 m,
    so its start lies well outside the 3 m success radius; the file is what the authoring
    tool writes from the scene's specs (``python -m traj_vln_mj.scene.authoring NAME``)."""
    scene = load_scene(name)
    assert scene.episodes
    authored = {e.episode_id: e for e in episodes_from_specs(scene)}
    assert sorted(authored) == sorted(e.episode_id for e in scene.episodes)
    for ep in scene.episodes:
        geodesic = scene.walkable.geodesic_distance(ep.start[:2], ep.goal[:2])
        assert geodesic >= MIN_SHIPPED_GEODESIC, (ep.episode_id, geodesic)
        assert ep.geodesic_distance == pytest.approx(geodesic, abs=1e-3)
        assert geodesic > ep.goal_radius + 1.0
        again = authored[ep.episode_id]
        np.testing.assert_allclose(ep.reference_path, again.reference_path, atol=1e-3)


def test_make_episode_refuses_a_short_episode(room_scene):
    _, scene = room_scene
    with pytest.raises(ShortEpisodeError, match=r"1\.\d\d m is below the required 5\.00 m"):
        make_episode(scene.walkable, "near", scene.name, "go", (1, 1), 0, (2.5, 1), min_geodesic=5)
    ep = make_episode(scene.walkable, "far", scene.name, "go", (1, 1), 0, (5, 5), min_geodesic=5)
    assert ep.geodesic_distance >= 5.0


def test_reference_path_keeps_clear_of_the_box_it_passes(room_scene):
    """The authored reference keeps 0.3 m from the central box where the shortest path grazes it."""
    _, scene = room_scene
    g = scene.walkable
    a, b = (1.0, 3.0), (5.0, 3.4)  # the straight line runs through the box in the middle
    ep = make_episode(g, "e", scene.name, "go around the box", a, 0.0, b)

    def min_clearance(path):
        ij = g.world_to_cell(np.asarray(path)[:, :2])
        return float(g.clearance[ij[:, 0], ij[:, 1]].min())

    assert min_clearance(g.shortest_path(a, b)) <= 0.1
    assert min_clearance(ep.reference_path) >= 0.3
    spacing = np.linalg.norm(np.diff(ep.reference_path, axis=0), axis=1)
    assert spacing.max() <= 0.25 + 1e-9
    assert ep.info["reference_length"] <= 1.15 * ep.geodesic_distance
