"""The loop talks only to the Plant and FrameSource protocols: a fake plant and a fake frame
source written here drive a whole episode without MuJoCo, a scene or a world."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.fakes import ScriptedPlanner
from traj_vln_mj.control.base import BodyState, Plant, PlantKind, PlantStep, SimulatedPlant
from traj_vln_mj.episode import EpisodeConfig, EpisodeIO, run_episode
from traj_vln_mj.errors import PlantError
from traj_vln_mj.geometry import Intrinsics, transform_points
from traj_vln_mj.outcomes import Termination
from traj_vln_mj.planners import ImageConfig
from traj_vln_mj.planners.base import ExecutionMode
from traj_vln_mj.robot import PinocchioCameras
from traj_vln_mj.sensors import Frame, FrameSource

K = Intrinsics(fx=200.0, fy=200.0, cx=80.0, cy=60.0, width=160, height=120)


class FakePlant:
    """Integrates twists exactly, but reports odometry offset by a fixed (dx, dy): a robot whose
    odometry is not the truth, and which knows no truth (a Plant, not a SimulatedPlant)."""

    kind = PlantKind.SDK

    def __init__(self, offset=(0.0, 0.0)):
        self.offset = np.array([*offset, 0.0])
        self.collisions = 0
        self.commands: list[tuple[float, float, float, float]] = []
        self._pose = np.zeros(3)
        self._t = 0.0

    @property
    def time(self) -> float:
        return self._t

    def reset(self, pose2d):
        self._pose = np.asarray(pose2d, dtype=np.float64).copy()
        self._t = 0.0

    def stop(self):
        return None

    def apply(self, twist, dt):
        self.commands.append((self._t, twist.vx, twist.vy, twist.wz))
        x, y, yaw = self._pose
        c, s = np.cos(yaw), np.sin(yaw)
        self._pose = np.array(
            [
                x + (c * twist.vx - s * twist.vy) * dt,
                y + (s * twist.vx + c * twist.vy) * dt,
                yaw + twist.wz * dt,
            ]
        )
        self._t += dt
        return PlantStep(self.odometry(), False)

    def odometry(self):
        return self._pose + self.offset

    def body_state(self):
        return BodyState()


class FlatFloorFrames:
    """Frames of an endless flat floor seen by a camera at ``base_T_cam`` (depth analytic)."""

    def __init__(self, base_T_cam: np.ndarray):
        self.base_T_cam = base_T_cam
        self.requests: list[str] = []

    @property
    def cameras(self):
        return ("neck", "head")

    def intrinsics(self, camera):
        return K

    def frame(self, camera, *, depth=True):
        self.requests.append(camera)
        v, u = np.mgrid[0 : K.height, 0 : K.width].astype(np.float64)
        rays_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
        r = self.base_T_cam[:3, :3]
        h = self.base_T_cam[2, 3]
        dz = rays_cam @ r[2]  # base-frame z of each ray per unit of camera z
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(dz < -1e-6, -h / dz, np.nan)
        rgb = np.full((K.height, K.width, 3), 128, dtype=np.uint8)
        return Frame(
            camera=camera,
            rgb=rgb,
            depth=z.astype(np.float32),
            intrinsics=K,
            base_T_cam=self.base_T_cam,
        )


def scripted(stage1: list[str], stage2: list[str]) -> ScriptedPlanner:
    """The shared scripted planner with this file's small images; execution resolved by the
    episode config."""
    images = ImageConfig(
        history_count=2, history_size=(64, 64), current_size=(160, 120), down_size=(160, 120)
    )
    return ScriptedPlanner(stage1, stage2, images=images, execution=ExecutionMode.AUTO)


def test_fakes_implement_the_protocols():
    plant = FakePlant()
    assert isinstance(plant, Plant) and not isinstance(plant, SimulatedPlant)
    assert isinstance(FlatFloorFrames(np.eye(4)), FrameSource)


@pytest.mark.parametrize("offset", [(0.0, 0.0), (1.5, -2.0)])
def test_an_episode_runs_on_a_fake_plant_and_frame_source(offset):
    """Stage 2 waypoints are deprojected with the robot's own base_T_cam and walked in its
    odometry frame: the robot ends where the drawn floor point was, whatever its odometry origin."""
    cameras = PinocchioCameras()
    base_T_cam = cameras.base_T_cam("head", BodyState())
    plant = FakePlant(offset)
    frames = FlatFloorFrames(base_T_cam)
    io = EpisodeIO(plant=plant, frames=frames, cameras=cameras, mounts=cameras.mounts)
    # the bottom-centre-ish pixel of the down view: a floor point ahead of the robot
    planner = scripted(["↓", "STOP"], ["[0.5,0.8]"])
    config = EpisodeConfig(execution=ExecutionMode.TRAJECTORY)
    result = run_episode(io, planner, config, instruction="walk ahead")
    assert result.termination is Termination.STOP
    assert result.metrics is None  # no scene: nothing to measure against
    assert frames.requests == ["neck", "head", "neck"]
    # where that pixel is on the floor, analytically
    uv = np.asarray(result.calls[0].pixels)
    ray = np.array([(uv[0, 0] - K.cx) / K.fx, (uv[0, 1] - K.cy) / K.fy, 1.0])
    r, t = base_T_cam[:3, :3], base_T_cam[:3, 3]
    s = -t[2] / (r[2] @ ray)
    floor_point = transform_points(base_T_cam, (s * ray)[None])[0]
    assert floor_point[0] > 0.3 and abs(floor_point[2]) < 1e-9
    reached = plant.odometry() - plant.offset
    follower = config.follower
    assert np.linalg.norm(reached[:2] - floor_point[:2]) < follower.reach_tolerance + 0.01
    waypoint = np.asarray(result.calls[0].waypoints_world[0])
    # (depth is sampled at the nearest pixel: a few millimetres on this 160x120 image)
    np.testing.assert_allclose(waypoint[:2], floor_point[:2] + np.asarray(offset), atol=5e-3)
    # the twists the loop sent are the ones the plant received, in order, with their times
    np.testing.assert_allclose(result.twists, np.asarray(plant.commands))


def test_a_robot_link_failure_ends_as_robot_error_with_the_record_kept(tmp_path):
    """Odometry going stale mid-walk (a PlantError from the plant) stops the episode as
    robot_error (exit code 1); the calls so far and the run folder are kept."""

    class Failing(FakePlant):
        def apply(self, twist, dt):
            if len(self.commands) == 3:
                raise PlantError("odometry on rt/odommodestate is stale (0.80 s > 0.5 s)")
            return super().apply(twist, dt)

    cameras = PinocchioCameras()
    plant = Failing()
    io = EpisodeIO(
        plant=plant,
        frames=FlatFloorFrames(cameras.base_T_cam("head", BodyState())),
        cameras=cameras,
        mounts=cameras.mounts,
    )
    planner = scripted(["↓", "STOP"], ["[0.5,0.8]"])
    config = EpisodeConfig(execution=ExecutionMode.TRAJECTORY)
    out = tmp_path / "run"
    result = run_episode(io, planner, config, instruction="walk ahead", out_dir=out, video=False)
    assert result.termination is Termination.ROBOT_ERROR
    assert result.termination.exit_code == 1
    assert result.calls[-1].error_type == "PlantError" and "stale" in result.calls[-1].error
    assert len(result.twists) == 4 and len(plant.commands) == 3
    assert json.loads((out / "episode.json").read_text())["termination"] == "robot_error"


def test_the_world_and_scene_call_forms_warn_and_run_the_same_episode():
    """run_episode(world) and run_episode(scene) are deprecated shims: a DeprecationWarning, and
    the same episode as run_episode(world.episode_io())."""
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    scene = load_scene("plain_room")
    episode = next(e for e in scene.episodes if e.episode_id == "plain_0")
    config = EpisodeConfig(max_calls=3)
    world = build_world(scene)
    try:
        io_result = run_episode(
            world.episode_io(), make_planner("teacher"), config, episode=episode
        )
        with pytest.warns(DeprecationWarning, match=r"world\.episode_io"):
            world_result = run_episode(world, make_planner("teacher"), config, episode=episode)
    finally:
        world.close()
    with pytest.warns(DeprecationWarning, match="a scene"):
        scene_result = run_episode(scene, make_planner("teacher"), config, episode=episode)
    assert len(io_result.calls) == 3
    np.testing.assert_array_equal(world_result.poses, io_result.poses)
    np.testing.assert_array_equal(scene_result.poses, io_result.poses)


def test_world_no_longer_imports_the_episode_loop():
    """EpisodeIO lives below world (episode_io.py): importing world loads no episode module."""
    import subprocess
    import sys

    code = "import sys, traj_vln_mj.world; print('traj_vln_mj.episode' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
