"""build_world(plant="physics"): the scene's physics world, the cameras on the walking torso, and
an episode under the physics plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("onnxruntime")

from traj_vln_mj.control.base import PlantKind, SimulatedPlant  # noqa: E402
from traj_vln_mj.control.follower import Twist  # noqa: E402
from traj_vln_mj.control.locomotion import LocomotionPolicyError, policy_resource  # noqa: E402
from traj_vln_mj.control.physics import PhysicsPlant  # noqa: E402
from traj_vln_mj.episode import EpisodeConfig, run_episode  # noqa: E402
from traj_vln_mj.errors import ConfigError  # noqa: E402
from traj_vln_mj.geometry import invert_transform, rotation_angle  # noqa: E402
from traj_vln_mj.outcomes import Termination  # noqa: E402
from traj_vln_mj.planners import make_planner  # noqa: E402
from traj_vln_mj.robot.model import world_T_cam_mujoco  # noqa: E402
from traj_vln_mj.robot.physics_model import OBSTACLE_PREFIX  # noqa: E402
from traj_vln_mj.scene import load_scene  # noqa: E402
from traj_vln_mj.world import build_world  # noqa: E402


@pytest.fixture(scope="module")
def world():
    try:
        policy_resource()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    w = build_world(load_scene("plain_room"), plant="physics")
    yield w
    w.close()


def test_physics_world_has_the_plant_motors_and_obstacles(world):
    assert isinstance(world.plant, PhysicsPlant) and isinstance(world.plant, SimulatedPlant)
    assert world.plant.kind is PlantKind.PHYSICS
    assert world.model.nu == 29 and world.model.opt.timestep == pytest.approx(0.005)
    names = [world.model.geom(g).name for g in range(world.model.ngeom)]
    assert sum(n.startswith(OBSTACLE_PREFIX) for n in names) > 0


def test_unknown_plant_is_one_line_error():
    with pytest.raises(ConfigError, match="plant 'wobbly' cannot be simulated here; use one of"):
        build_world(load_scene("plain_room"), plant="wobbly")


def test_base_T_cam_from_the_body_state_is_the_rendered_camera(world):
    """While walking, the robot's base_T_cam (pinocchio: joints, pelvis roll / pitch / height
    from body_state, the mount) equals MuJoCo's pose of the rendered camera; the head camera
    really moves relative to the base (sway)."""
    plant = world.plant
    plant.reset(np.array([3.0, 1.0, math.pi / 2]))
    heights = []
    for _ in range(20):
        plant.apply(Twist(0.4, 0.0, 0.1), 0.1)
        for cam in ("head", "neck"):
            # from the TRUE body state (body_state() is the estimator's late, noisy view)
            ours = world.cameras().base_T_cam(cam, plant.true_body_state())
            world_T_cam = world_T_cam_mujoco(world.data, world.model.camera(cam).id)
            truth = invert_transform(world.world_T_base()) @ world_T_cam
            np.testing.assert_allclose(ours[:3, 3], truth[:3, 3], atol=1e-5)
            assert rotation_angle(ours[:3, :3], truth[:3, :3]) < 1e-5
        head = world.cameras().base_T_cam("head", plant.true_body_state())
        heights.append(head[2, 3])
    assert np.ptp(heights) > 0.005


def test_episode_under_physics_reaches_the_goal(world, tmp_path):
    """plain_0 with the teacher on the physics plant: STOP at the goal, no fall; the run config
    records the plant when run through the CLI (see test_run_physics_cli)."""
    episode = next(e for e in world.scene.episodes if e.episode_id == "plain_0")
    result = run_episode(world, make_planner("teacher"), EpisodeConfig(), episode=episode)
    assert result.termination == "stop"
    assert result.metrics.sr == 1.0
    assert result.falls == 0


def test_run_physics_cli(tmp_path):
    """``run --plant physics``: exit 0, the run config saves the plant."""
    import json

    from traj_vln_mj.run import main

    try:
        policy_resource()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    out = tmp_path / "run"
    code = main(
        ["plain_room", "--episode", "plain_1", "--plant", "physics", "--no-video"]
        + ["--out", str(out), "--max-calls", "3"]
    )
    assert code == Termination.MAX_CALLS.exit_code  # 3 calls are not enough for plain_1
    data = json.loads((out / "episode.json").read_text())
    assert data["config"]["run"]["plant"] == "physics"
    assert data["falls"] == 0


def test_a_fall_ends_the_episode_as_fell():
    """A plant whose fall threshold is above the standing pelvis 'falls' in its first control
    period: the episode ends as ``fell`` with one fall recorded (exit code 7 for ``run``)."""
    from traj_vln_mj.control.physics import PhysicsPlantConfig

    try:
        policy_resource()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))
    scene = load_scene("plain_room")
    w = build_world(scene, plant="physics", plant_config=PhysicsPlantConfig(fall_height=0.9))
    try:
        episode = next(e for e in scene.episodes if e.episode_id == "plain_0")
        result = run_episode(w, make_planner("teacher"), EpisodeConfig(), episode=episode)
    finally:
        w.close()
    assert result.termination == Termination.FELL
    assert result.falls == 1 and result.metrics.falls == 1  # metrics.json counts falls
    assert Termination.FELL.exit_code == 7
