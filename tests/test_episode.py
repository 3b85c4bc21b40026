"""The episode loop end to end on the plain room: teacher success, outputs, robustness."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.episode import EpisodeConfig, run_episode, uniform_history
from traj_vln_mj.errors import EpisodeError, PlannerError, UnknownNameError
from traj_vln_mj.planners import ImageConfig, make_planner
from traj_vln_mj.run import main
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


@pytest.fixture(scope="module")
def world():
    w = build_world(load_scene("plain_room"))
    yield w
    w.close()


def scripted(*args, **kwargs) -> ScriptedPlanner:
    """The shared scripted planner with the 8-frame history these tests check."""
    return ScriptedPlanner(*args, images=ImageConfig(history_count=8), **kwargs)


def test_teacher_succeeds_in_both_modes(world):
    scene = world.scene
    for mode in ("teacher", "pixel-goal"):
        for episode in scene.episodes[:2]:
            result = run_episode(world, make_planner(mode), EpisodeConfig(), episode=episode)
            m = result.metrics
            assert result.termination == "stop", (mode, episode.episode_id)
            assert m.sr == 1.0 and m.ne < 1.0 and m.ndtw > 0.7, (mode, episode.episode_id, m)
            assert m.collisions <= 20  # control periods spent sliding along furniture


def test_cli_writes_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["plain_room", "--episode", "plain_1", "--out", str(out), "--seed", "3"])
    assert rc == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(out)
    episode = json.loads((out / "episode.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    assert episode["termination"] == "stop" and metrics["sr"] == 1.0
    assert set(metrics) >= {
        "ne",
        "os",
        "sr",
        "spl",
        "ndtw",
        "sdtw",
        "path_length",
        "collisions",
        "planner_calls",
        "wall_time_s",
        "sim_time_s",
    }
    assert episode["config"]["run"]["seed"] == 3
    down_calls = [c for c in episode["calls"] if c["stage2_text"]]
    assert down_calls and all(c["waypoints_base"] for c in down_calls)
    assert episode["calls"][-1]["stage1_text"] == "STOP"
    assert len(episode["poses"]["values"]) > 10
    import imageio.v2 as imageio

    reader = imageio.get_reader(out / "video.mp4")
    first = reader.get_data(0)
    assert first.shape == (576, 1280, 3) and reader.count_frames() > 5  # + caption strip
    reader.close()
    assert cv2.imread(str(out / "map.png")) is not None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "no temp folder left"


def test_malformed_answers_are_retried_then_end_the_episode(world):
    planner = scripted(["go forward please"])
    result = run_episode(
        world, planner, EpisodeConfig(max_parse_retries=2), instruction="walk to the small box"
    )
    assert result.termination == "parse_failure"
    assert planner.calls1 == 3 and result.calls[-1].attempts == 3
    assert "PlanParseError" in result.calls[-1].error
    assert result.metrics.parse_failures == 3 and result.metrics.sr == 0.0


def test_malformed_trajectory_then_recovery(world):
    planner = scripted(["↓", "STOP"], ["[0.5,0.9", "[0.5,0.85]"])
    result = run_episode(world, planner, EpisodeConfig(), instruction="walk to the small box")
    assert result.termination == "stop"
    assert result.calls[0].attempts == 2 and result.calls[0].waypoints_world


def test_planner_errors_end_the_episode_with_a_reason(world):
    result = run_episode(
        world,
        scripted(["↓"], raise_at=("stage1", None, PlannerError("model crashed"))),
        EpisodeConfig(),
        instruction="walk to the small box",
    )
    assert result.termination == "planner_error"
    assert "model crashed" in result.calls[0].error


def test_pixels_without_depth_are_skipped(world):
    # v = 0.0 is the top row of the down-looking view: far beyond the depth range -> NaN
    planner = scripted(["↓", "STOP"], ["[0.5,0.0] [0.5,0.8]"])
    result = run_episode(
        world, planner, EpisodeConfig(), instruction="walk to the small box", start=(3.0, 3.0, 0.0)
    )
    first = result.calls[0]
    assert first.skipped_pixels in (0, 1)
    assert len(first.waypoints_world) == 2 - first.skipped_pixels


def test_no_progress_ends_as_stuck(world):
    planner = scripted(["←", "→"])
    result = run_episode(world, planner, EpisodeConfig(stuck_calls=4), instruction="the small box")
    assert result.termination == "stuck" and len(result.calls) == 4


def test_turns_are_executed_by_the_controller(world):
    planner = scripted(["←←←", "STOP"])
    result = run_episode(
        world, planner, EpisodeConfig(), instruction="walk to the small box", start=(3.0, 3.0, 0.0)
    )
    assert math.isclose(result.calls[0].pose_after[2], math.radians(45), abs_tol=math.radians(1))
    np.testing.assert_allclose(result.calls[0].pose_after[:2], [3.0, 3.0], atol=1e-9)


def test_history_is_uniform_with_a_fixed_count(world):
    planner = scripted(["←"] * 11 + ["STOP"])
    run_episode(world, planner, EpisodeConfig(stuck_calls=50), instruction="walk to the small box")
    counts = [len(r.history) for r in planner.requests]
    assert counts[:9] == list(range(9)) and set(counts[9:]) == {8}
    h = planner.requests[-1].history[0]
    assert h.shape == (384, 384, 3)  # 392 rounded to Qwen3-VL's 32-pixel merged patch
    assert planner.requests[-1].current.shape == (480, 640, 3)
    frames = [np.full((1, 1), i) for i in range(20)]
    picked = [int(f[0, 0]) for f in uniform_history(frames, 8)]
    assert picked[0] == 0 and picked[-1] == 19 and len(picked) == 8


def test_bad_input_gets_specific_errors(world, tmp_path):
    with pytest.raises(EpisodeError, match="empty"):
        run_episode(world, scripted(["STOP"]), instruction="  ")
    with pytest.raises(EpisodeError, match="known labels: box"):
        run_episode(world, scripted(["STOP"]), instruction="walk to the fireplace")
    with pytest.raises(EpisodeError, match="off the walkable floor"):
        run_episode(world, scripted(["STOP"]), instruction="go", goal=(-50.0, 0.0))
    box = next(o for o in world.scene.objects)
    with pytest.raises(EpisodeError, match="not on free floor"):
        run_episode(
            world,
            scripted(["STOP"]),
            instruction="walk to the small box",
            start=(box.position[0], box.position[1], 0.0),
        )
    with pytest.raises(UnknownNameError, match="teacher"):
        make_planner("no-such-planner")
    out = tmp_path / "never"
    assert main(["plain_room", "walk to the fireplace", "--out", str(out)]) == 2
    assert not out.exists() and not list(tmp_path.iterdir())
    assert main(["plain_room", "--episode", "nope", "--out", str(out)]) == 2


def test_plant_never_enters_obstacles(world):
    from traj_vln_mj.control import Twist

    plant = world.plant
    grid = world.scene.walkable
    plant.reset(np.array([3.0, 3.0, 0.0]))
    for _ in range(300):  # drive straight into the east wall, then along it
        step = plant.apply(Twist(0.5, 0.2, 0.0), 0.1)
        assert grid.is_free(step.pose2d[:2])
    assert plant.collisions > 0
    feet = [world.data.site_xpos[world.model.site(s).id][2] for s in ("left_foot", "right_foot")]
    assert max(feet) < 0.06 and min(feet) > -0.01


def test_world_base_T_cam_matches_the_robot_kinematics(world):
    from traj_vln_mj.robot import RobotState

    world.plant.reset(np.array([3.0, 2.0, 0.3]))
    robot = RobotState(world.model, world.data)
    for cam in ("head", "neck"):
        np.testing.assert_allclose(world.base_T_cam(cam), robot.base_T_cam(cam), atol=1e-5)


def test_cli_runs_on_a_bare_mesh_file(tmp_path):
    import trimesh

    from tests._scene_fixtures import room_mesh, write_glb

    glb = write_glb(tmp_path / "room.glb", room_mesh(size=5.0))
    out = tmp_path / "run"
    rc = main(
        [
            str(glb),
            "walk to the far corner",
            "--start",
            "1",
            "1",
            "0.0",
            "--goal",
            "4",
            "4",
            "--out",
            str(out),
            "--no-video",
            "--max-calls",
            "40",
        ]
    )
    assert rc == 0 and trimesh is not None
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sr"] == 1.0
    assert not (out / "video.mp4").exists()


def test_cli_reads_a_toml_config_and_saves_it(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('episode = "plain_4"\nvideo = false\nmax_calls = 30\nseed = 7\n')
    out = tmp_path / "run"
    assert main(["plain_room", "--config", str(cfg), "--out", str(out), "--seed", "8"]) == 0
    saved = json.loads((out / "episode.json").read_text())["config"]
    assert saved["run"]["max_calls"] == 30 and saved["run"]["seed"] == 8  # command line wins
    assert saved["episode"]["max_calls"] == 30
    bad = tmp_path / "bad.toml"
    bad.write_text("max_cals = 3\n")
    assert main(["plain_room", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_plant_slides_along_an_obstacle_instead_of_sticking(world):
    from traj_vln_mj.control import Twist

    plant = world.plant
    grid = world.scene.walkable
    # the 0.6 m box at (1.5, 1.5), inflated by the robot radius, tops out near y = 2.05; drive
    # east-south-east into its top edge: the plant must slide along it and come out past it
    plant.reset(np.array([0.7, 2.15, -0.15]))
    for _ in range(80):
        step = plant.apply(Twist(0.5, 0.0, 0.0), 0.1)
        assert grid.is_free(step.pose2d[:2])
    assert plant.collisions > 0 and plant.pose2d[0] > 2.3


def test_same_seed_same_episode_when_a_noisy_world_is_reused():
    w = build_world(load_scene("plain_room"), depth_noise=True)
    try:
        ep = w.scene.episodes[1]
        runs = [
            run_episode(w, make_planner("teacher"), EpisodeConfig(seed=s), episode=ep, video=False)
            for s in (5, 6, 5)
        ]
    finally:
        w.close()
    np.testing.assert_array_equal(runs[0].poses, runs[2].poses)
    waypoints = [[c.waypoints_base for c in r.calls] for r in runs]
    assert waypoints[0] == waypoints[2] and waypoints[0] != waypoints[1]


def test_the_shipped_example_config_parses():
    from pathlib import Path

    from traj_vln_mj.run import parse_args

    cfg = Path(__file__).resolve().parents[1] / "configs" / "run.toml"
    args = parse_args(["--config", str(cfg), "--max-calls", "3"])
    assert (args.scene, args.episode, args.planner, args.max_calls) == (
        "apartment_1",
        "a1_0",
        "teacher",
        3,
    )


def test_the_run_prints_and_records_what_the_instruction_was_grounded_to(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["plain_room", "walk to the blue box", "--out", str(out), "--no-video"])
    assert rc == 0
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if ln.startswith("grounded: "))
    assert "blue box" in line
    grounded = json.loads((out / "episode.json").read_text())["grounded"]
    assert [g["label"] for g in grounded] == ["box"] and grounded[0]["colour"] == "blue"
    assert grounded[0]["position"][:2] == pytest.approx([4.5, 2.0], abs=0.3)


def test_world_camera_models_follow_the_mounts_they_were_built_for(world):
    """One camera model per distinct set of mounts, built once, found by content: a dict freed
    after use cannot hand its model to a new dict that reuses its id."""
    from traj_vln_mj.extrinsics.mount_edit import perturbed_mounts

    world.plant.reset(np.array([3.0, 2.0, 0.3]))
    truth = world.base_T_cam("head")
    assert world.cameras() is world.cameras(dict(world.mounts))
    believed = perturbed_mounts(world.mounts, "head", z=0.05)
    moved = world.base_T_cam("head", believed)
    assert moved[2, 3] == pytest.approx(truth[2, 3] + 0.05, abs=1e-6)
    assert world.cameras(believed) is world.cameras(perturbed_mounts(world.mounts, "head", z=0.05))
    del believed
    fresh = [dict(world.mounts) for _ in range(200)]  # some reuse the freed dict's id
    for mounts in fresh:
        np.testing.assert_allclose(world.base_T_cam("head", mounts), truth, atol=1e-9)
