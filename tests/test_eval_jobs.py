"""The eval job list: inputs, stable keys and seeds, duplicates, errors that say what is valid."""

from __future__ import annotations

import gzip
import json
import math

import pytest
from eval_support import episode_dict, write_episode_file

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.eval.jobs import (
    SHIPPED_SPLIT,
    build_jobs,
    episode_seed,
    job_id,
    parse_sweep,
    split_name,
)

SCENE = "plain_room"


def _yaw_quat(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


@pytest.fixture(scope="module")
def shipped():
    return build_jobs([SCENE])


def test_seed_depends_on_run_seed_and_episode_only():
    assert episode_seed(0, "a", "1") == episode_seed(0, "a", "1")
    assert episode_seed(0, "a", "1") != episode_seed(1, "a", "1")
    assert episode_seed(0, "a", "1") != episode_seed(0, "b", "1")
    assert 0 <= episode_seed(123, "x", "y") < 2**31
    # pinned: a change here silently changes every stored evaluation
    assert episode_seed(0, "plain_room", "plain_0") == 640534651
    assert job_id("s", "e", 4) == "s/e/w4"


def test_shipped_scene_gives_its_episodes_in_stable_order(shipped):
    assert shipped and all(j.scene == SCENE and j.split == SHIPPED_SPLIT for j in shipped)
    assert [j.episode_id for j in shipped] == sorted(j.episode_id for j in shipped)
    assert len({j.key for j in shipped}) == len(shipped)
    assert shipped[0].key == (SCENE, shipped[0].episode_id, 1)


def test_sweep_multiplies_jobs_and_keeps_the_episode_seed(shipped):
    jobs = build_jobs([SCENE], waypoints=(4, 1, 2, 2))
    assert len(jobs) == 3 * len(shipped)
    seeds = {}
    for j in jobs:
        seeds.setdefault(j.episode_id, set()).add(j.seed)
    assert all(len(s) == 1 for s in seeds.values())  # paired across the sweep
    assert build_jobs([SCENE], seed=5)[0].seed != shipped[0].seed


def test_episode_files_ours_and_vlnce_gz(tmp_path, shipped):
    ours = write_episode_file(
        tmp_path / "val_seen.json",
        [episode_dict("e1", SCENE, [3.0, 1.0, 0.0], _yaw_quat(1.57), [3.0, 5.0, 0.0], "go")],
    )
    habitat = {
        "episodes": [
            dict(
                episode_dict(
                    "7",
                    "mp3d/plain_room/plain_room.glb",
                    [3.0, 0.0, -1.0],
                    [0, 0, 0, 1],
                    [3.0, 0.0, -5.0],
                    "walk",
                )
            )
        ]
    }
    gz = tmp_path / "val_unseen.json.gz"
    gz.write_bytes(gzip.compress(json.dumps(habitat).encode()))
    jobs = build_jobs([str(ours), str(gz), SCENE])
    by_split = {j.split: j for j in jobs}
    assert set(by_split) == {"val_seen", "val_unseen", SHIPPED_SPLIT}
    assert by_split["val_unseen"].scene == SCENE  # mp3d/<scan>/<scan>.glb -> the shipped scene
    assert by_split["val_unseen"].episode.start[1] == pytest.approx(1.0)  # y-up converted
    assert len(jobs) == 2 + len(shipped)
    assert split_name("a/b/val_unseen.json.gz") == "val_unseen"


def test_same_episode_twice_is_kept_once_different_content_is_an_error(tmp_path, shipped):
    first = shipped[0].episode
    same = write_episode_file(
        tmp_path / "same.json",
        [
            episode_dict(
                first.episode_id,
                SCENE,
                list(first.start),
                _yaw_quat(first.start_yaw),
                list(first.goals[0]),
                first.instruction,
            )
        ],
    )
    assert len(build_jobs([SCENE, str(same)])) == len(shipped)
    other = write_episode_file(
        tmp_path / "other.json",
        [
            episode_dict(
                first.episode_id,
                SCENE,
                list(first.start),
                _yaw_quat(first.start_yaw),
                list(first.goals[0]),
                "a different instruction",
            )
        ],
    )
    with pytest.raises(ConfigError, match="appears twice with different content"):
        build_jobs([SCENE, str(other)])


def test_errors_name_the_valid_inputs(tmp_path):
    with pytest.raises(ConfigError, match="shipped scenes: .*plain_room"):
        build_jobs(["no_such_scene"])
    with pytest.raises(ConfigError, match="does not exist"):
        build_jobs([str(tmp_path / "missing.json")])
    with pytest.raises(ConfigError, match="at least one EPISODES"):
        build_jobs([])
    unknown = write_episode_file(
        tmp_path / "x.json",
        [episode_dict("1", "mp3d/abc/abc.glb", [0, 0, 0], [0, 0, 0, 1], [1, 0, 0], "go")],
    )
    with pytest.raises(ConfigError, match="--scene-root"):
        build_jobs([str(unknown)])
    forced = build_jobs([str(unknown)], scene=SCENE)
    assert forced[0].scene == SCENE and forced[0].scene_source == SCENE


def test_parse_sweep():
    assert parse_sweep("8,1, 2,4,2") == (1, 2, 4, 8)
    assert parse_sweep(None) is None
    for bad in ("", "0,1", "a,b", "1.5"):
        with pytest.raises(ConfigError, match="e.g. 1,2,4,8"):
            parse_sweep(bad)


def test_forced_scene_names(tmp_path):
    from traj_vln_mj.eval.jobs import forced_scene_name

    (tmp_path / "my_flat").mkdir()
    assert forced_scene_name("plain_room", ["plain_room"]) == "plain_room"
    assert forced_scene_name(str(tmp_path / "my_flat" / "scene.toml"), []) == "my_flat"
    assert forced_scene_name(str(tmp_path / "my_flat"), []) == "my_flat"
    assert forced_scene_name("data/scan.glb", []) == "scan"
