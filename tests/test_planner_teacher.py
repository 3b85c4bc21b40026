"""The teacher: stage-1 decisions from the geodesic path, stage-2 supervision that round-trips."""

from __future__ import annotations

import math

import numpy as np
import pytest

from traj_vln_mj.geometry import denormalize_pixels, deproject_pixels, invert_transform
from traj_vln_mj.grammar import LookDown, Stop, Turn, parse_stage1, parse_trajectory
from traj_vln_mj.planners import Privileged, Stage1Request, Stage2Request, make_planner
from traj_vln_mj.planners.teacher import resample_path, straight_clearance
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world

pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")

#: A free straight corridor of the plain room (between its boxes), world metres.
START = (1.0, 3.25, 0.0)
GOAL = np.array([5.3, 3.25, 0.0])


@pytest.fixture(scope="module")
def world():
    w = build_world(load_scene("plain_room"))
    yield w
    w.close()


def _request(world, pose, goal, down=None):
    priv = Privileged(
        base_pose2d=np.asarray(pose, float),
        goal=np.asarray(goal, float),
        down_frame=down,
        scene=world.scene,
    )
    img = np.zeros((480, 640, 3), np.uint8)
    return Stage1Request(instruction="go", history=(), current=img, privileged=priv)


def test_resample_path_spacing_and_end():
    pts = resample_path(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.6]]), 0.25)
    np.testing.assert_allclose(pts[0], [0.25, 0.0])
    np.testing.assert_allclose(pts[-1], [1.0, 0.6])
    steps = np.linalg.norm(np.diff(np.vstack([[0, 0], pts]), axis=0), axis=1)
    assert np.all(steps <= 0.25 + 1e-9)


def test_stage1_stop_turn_and_look_down(world):
    teacher = make_planner("teacher")
    goal = GOAL
    teacher.reset("go")
    assert parse_stage1(teacher.stage1(_request(world, (5.0, 3.25, 0.0), goal))) == Stop()
    # goal straight ahead along a free corridor (+x, yaw 0): look down
    assert parse_stage1(teacher.stage1(_request(world, START, goal))) == LookDown()
    # goal behind: turn about 180 degrees
    action = parse_stage1(teacher.stage1(_request(world, (1.0, 3.25, math.pi), goal)))
    assert isinstance(action, Turn) and abs(action.steps) >= 11
    # goal to the left: a left turn of about 90 degrees
    action = parse_stage1(teacher.stage1(_request(world, (1.0, 3.25, -math.pi / 2), goal)))
    assert action == Turn(6)


def test_stage2_supervision_deprojects_back_onto_the_path(world):
    teacher = make_planner("teacher")
    pose, goal = np.array(START), GOAL
    world.plant.reset(pose)
    down = world.sensors.render(world.data, "head")
    req1 = _request(world, pose, goal)
    priv = Privileged(base_pose2d=pose, goal=goal, down_frame=down, scene=world.scene)
    text = teacher.stage2(
        Stage2Request(stage1=req1, stage1_answer="↓", down=down.rgb, privileged=priv)
    )
    uv = denormalize_pixels(parse_trajectory(text), down.intrinsics)
    assert len(uv) >= 4
    # near to far: rows go up the image
    assert np.all(np.diff(uv[:, 1]) < 0)
    base_T_cam = invert_transform(world.world_T_base()) @ down.world_T_cam
    pts = deproject_pixels(uv, down.depth, down.intrinsics, base_T_cam)
    assert np.all(np.isfinite(pts))
    forward, left = pts[:, 0], pts[:, 1]
    # the geodesic path along the free corridor is straight: forward grows, lateral offset ~ 0
    assert np.all(np.diff(forward) > 0) and np.abs(left).max() < 0.03, pts
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=0.02)  # on the floor
    # points are the 0.25 m resampled path (rounded to 3 decimals of the image)
    gaps = np.diff(forward)
    assert np.all((gaps > 0.2) & (gaps < 0.55))


def test_pixel_goal_answers_the_final_point_of_a_straight_clear_path(world):
    pose, goal = np.array(START), GOAL
    world.plant.reset(pose)
    down = world.sensors.render(world.data, "head")
    priv = Privileged(base_pose2d=pose, goal=goal, down_frame=down, scene=world.scene)
    req1 = _request(world, pose, goal)
    req2 = Stage2Request(stage1=req1, stage1_answer="↓", down=down.rgb, privileged=priv)
    full = parse_trajectory(make_planner("teacher").stage2(req2))
    last = parse_trajectory(make_planner("pixel-goal").stage2(req2))
    assert len(last) == 1
    np.testing.assert_allclose(last[0], full[-1])


def test_teacher_needs_privileged_input():
    from traj_vln_mj.errors import PlannerError

    req = Stage1Request(instruction="go", history=(), current=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(PlannerError, match="privileged"):
        make_planner("teacher").stage1(req)


def test_straight_clearance_of_segments_in_the_plain_room(world):
    grid = world.scene.walkable
    # along the free corridor y = 3.25 between the boxes: the nearest obstacle is the large box
    # (y 4.2 .. 4.8, inflated by the 0.25 m robot radius to 3.95), 0.7 m away, up to a cell
    clear = straight_clearance(grid, np.array([1.0, 3.25]), np.array([5.0, 3.25]))
    assert 0.65 <= clear <= 0.75
    # a segment through the small box at (1.5, 1.5) has none
    assert straight_clearance(grid, np.array([0.7, 0.7]), np.array([2.3, 2.3])) == 0.0
    # the start itself may hug a wall: its first 0.1 m are not counted
    near_wall = np.array([0.35, 3.25])
    assert grid.clearance[tuple(grid.world_to_cell(near_wall))] < 0.1
    assert straight_clearance(grid, near_wall, np.array([2.0, 3.25])) >= 0.1


@pytest.mark.parametrize("planner", ["teacher", "pixel-goal"])
def test_teacher_and_pixel_goal_do_not_scrape_furniture_on_a_hard_episode(planner):
    """a2_0 leaves the hallway through a 1.1 m door and turns past a sofa and armchair: the
    teacher scraped furniture in 20 control periods there and pixel-goal in 5 before its paths
    kept clear of corners and the follower stopped cutting them."""
    from traj_vln_mj.episode import EpisodeConfig, run_episode

    scene = load_scene("apartment_2")
    (episode,) = [e for e in scene.episodes if e.episode_id == "a2_0"]
    result = run_episode(
        scene, make_planner(planner), EpisodeConfig(), episode=episode, video=False
    )
    assert result.metrics.sr == 1.0
    assert result.metrics.collisions <= 1
