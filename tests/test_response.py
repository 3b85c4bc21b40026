"""The response plant: the field report's behaviour, first-order tracking, lapses, sway on the
rendered cameras, and the profile loader's one-line errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from traj_vln_mj.control.base import PlantKind, SimulatedPlant
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import (
    CommandResponse,
    ResponseModel,
    ResponsePlant,
    ResponseProfile,
    Tracking,
    load_response_profile,
    profile_from_dict,
    profile_to_toml,
)
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import invert_transform, world_T_base_from_pose2d
from traj_vln_mj.robot.constants import G1

DT = 0.1  # the follower's control period


@pytest.fixture(scope="module")
def world():
    from traj_vln_mj.scene import load_scene
    from traj_vln_mj.world import build_world

    w = build_world(load_scene("plain_room"), plant="response")
    yield w
    w.close()


@pytest.fixture(scope="module")
def start(world):
    ep = world.scene.episodes[0]
    return np.array([ep.start[0], ep.start[1], ep.start_yaw])


def _drive(plant, start, speed: float, seconds: float, *, pulse: float | None = None):
    """Re-send ``speed`` forward every period (only for ``pulse`` s when given); (t, distance)."""
    plant.reset(start)
    out = []
    for k in range(round(seconds / DT)):
        on = pulse is None or k * DT < pulse - 1e-9
        plant.apply(Twist(speed if on else 0.0), DT)
        out.append((plant.time, float(np.linalg.norm(plant.true_pose2d()[:2] - start[:2]))))
    return np.array(out)


def test_is_a_simulated_plant(world):
    assert isinstance(world.plant, ResponsePlant)
    assert isinstance(world.plant, SimulatedPlant)
    assert world.plant.kind is PlantKind.RESPONSE


@pytest.mark.parametrize("speed", [0.08, 0.12])
def test_speeds_in_the_dead_band_move_nothing_in_three_seconds(world, start, speed):
    run = _drive(world.plant, start, speed, 3.0)
    assert run[-1, 1] < 1e-9


def test_field_report_start_latency_and_settled_speed(world, start):
    run = _drive(world.plant, start, 0.3, 4.0)
    onset = run[np.argmax(run[:, 1] > 0.005), 0]
    assert 0.25 <= onset <= 1.0
    settled = (run[-1, 1] - run[-11, 1]) / 1.0  # metres over the last second
    assert 0.6 * 0.3 <= settled <= 1.1 * 0.3
    # 0.20 m/s moves it (above the dead band)
    assert _drive(world.plant, start, 0.2, 3.0)[-1, 1] > 0.1


def test_short_pulse_starts_no_step_a_longer_one_does(world, start):
    assert _drive(world.plant, start, 0.3, 3.0, pulse=0.25)[-1, 1] < 1e-9
    assert _drive(world.plant, start, 0.3, 3.0, pulse=0.45)[-1, 1] > 0.01


def test_command_lapses_after_its_duration(world, start):
    plant = world.plant
    plant.reset(start)
    plant.command(Twist(0.4), 1.0)  # a non-continuous Move, sent once
    speeds = []
    for _ in range(40):
        plant.advance(DT)
        speeds.append(plant.velocity[0])
    # moved, then stopped: the command was in effect from latency to latency + 1 s
    assert max(speeds) > 0.2
    assert speeds[-1] == 0.0
    travelled = float(np.linalg.norm(plant.true_pose2d()[:2] - start[:2]))
    assert 0.05 < travelled < 0.4 * 1.0
    # the same command re-sent every period keeps going
    run = _drive(plant, start, 0.4, 4.0)
    assert run[-1, 1] - run[-11, 1] > 0.25


def test_first_order_tracking_matches_the_closed_form():
    """After the gait starts the speed is gain * c * (1 - exp(-t / tau_rise)) (no accel clip)."""
    profile = ResponseProfile(
        tracking=Tracking(gain_vx=0.8, tau_rise_s=0.3, tau_stop_s=0.2, accel_linear=10.0)
    )
    m = ResponseModel(profile)
    h = profile.substep_s
    rows = []
    for _ in range(300):
        m.command(Twist(0.5), 0.25)
        rows.append(m.advance(h)[0])
        rows[-1] = (m.time, m.velocity[0], m.walking)
    rows = np.array(rows, dtype=float)
    k0 = int(np.argmax(rows[:, 2] > 0))  # first substep walking
    assert rows[k0, 0] == pytest.approx(0.15 + 0.35, abs=1.5 * h)  # latency + start hold
    n = np.arange(len(rows) - k0) + 1
    expected = 0.8 * 0.5 * (1 - np.exp(-n * h / 0.3))
    np.testing.assert_allclose(rows[k0:, 1], expected, atol=1e-9)
    # stopping decays with tau_stop
    v0 = m.velocity[0]
    m.advance(0.15 + 0.25)  # latency + the last command's duration: now decaying
    vals = []
    for _ in range(10):
        m.advance(h)
        vals.append(m.velocity[0])
    ratio = np.array(vals[1:]) / np.array(vals[:-1])
    np.testing.assert_allclose(ratio, math.exp(-h / 0.2), rtol=1e-6)
    assert vals[0] < v0


def test_acceleration_limit_clips_the_rise():
    profile = ResponseProfile(
        command=CommandResponse(latency_s=0.0, start_hold_s=0.0),
        tracking=Tracking(tau_rise_s=0.01, accel_linear=1.0),
    )
    m = ResponseModel(profile)
    m.command(Twist(0.5), 10.0)
    m.advance(0.2)
    assert m.velocity[0] == pytest.approx(0.2, abs=0.011)  # 1 m/s^2 for about 0.2 s


def test_sway_reaches_the_rendered_cameras_and_the_body_state(world, start):
    plant = world.plant
    plant.reset(start)
    upright = world.sensors.world_T_cam(world.data, G1.HEAD_CAMERA)
    base0 = world_T_base_from_pose2d(*plant.true_pose2d())
    rolls, tilts = [], []
    for _ in range(30):
        plant.apply(Twist(0.0, 0.0, 0.0), DT)
    for _ in range(30):
        plant.apply(Twist(0.4), DT)
        b = plant.true_body_state()
        rolls.append(b.pelvis_roll)
        world_T_cam = world.sensors.world_T_cam(world.data, G1.HEAD_CAMERA)
        # what the true body state gives is where the camera really is
        world_T_base = world_T_base_from_pose2d(*plant.true_pose2d())
        true_base_T_cam = invert_transform(world_T_base) @ world_T_cam
        cameras = world.cameras()
        np.testing.assert_allclose(
            cameras.base_T_cam(G1.HEAD_CAMERA, b), true_base_T_cam, atol=2e-3
        )
        # the robot's estimate (the IMU late and noisy, [sensing]) is near it, not on it
        np.testing.assert_allclose(world.base_T_cam(G1.HEAD_CAMERA), true_base_T_cam, atol=1e-2)
        # the camera turned relative to the base versus the upright standing pose
        r = (invert_transform(base0) @ upright)[:3, :3].T @ true_base_T_cam[:3, :3]
        tilts.append(math.degrees(math.acos(min(1.0, (np.trace(r) - 1) / 2))))
    assert math.degrees(np.ptp(rolls)) > 4.0  # the shipped 6.5 deg peak to peak roll
    assert max(tilts) > 2.0


def test_runs_are_deterministic(world, start):
    a = _drive(world.plant, start, 0.35, 2.0)
    b = _drive(world.plant, start, 0.35, 2.0)
    np.testing.assert_array_equal(a, b)


def test_shipped_profile_uses_the_field_report():
    p = load_response_profile()
    assert 0.12 < p.command.dead_band_linear < 0.20
    assert 0.25 < p.command.start_hold_s < 0.45
    assert p.command.latency_s + p.command.start_hold_s == pytest.approx(0.5, abs=0.1)
    assert p.command.command_duration_s > DT


def test_profile_round_trips_through_toml(tmp_path):
    p = dataclasses.replace(load_response_profile(), substep_s=0.005)
    path = tmp_path / "p.toml"
    path.write_text(profile_to_toml(p, {"tracking.gain_vx": "fitted"}))
    assert load_response_profile(path) == p
    assert "# fitted" in path.read_text()


@pytest.mark.parametrize(
    ("raw", "names"),
    [
        ({"tracking": {"gain_vz": 1.0}}, "tracking: unknown key gain_vz"),
        ({"tracking": {"tau_rise_s": "fast"}}, "tracking.tau_rise_s"),
        ({"tracking": {"tau_rise_s": -1.0}}, "tracking.tau_rise_s"),
        ({"command": {"latency_s": -0.1}}, "command.latency_s"),
        ({"odometry": {"position_rw": -1.0}}, "position_rw"),
        ({"odometry": {"seed": 1.5}}, "odometry.seed"),
        ({"swing": {}}, "swing"),
        ({"sway": 3}, "sway"),
    ],
)
def test_profile_errors_name_the_field(raw, names):
    with pytest.raises(ConfigError) as info:
        profile_from_dict(raw, source="p.toml")
    msg = str(info.value)
    assert names in msg and "\n" not in msg and msg.startswith("p.toml")


def test_missing_or_broken_profile_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_response_profile(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[tracking\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_response_profile(bad)


def test_run_cli_episode_succeeds_and_records_truth_and_odometry(tmp_path):
    """``run --plant response``: SR 1; episode.json keeps the true poses (metrics) and the
    drifting odometry (what the controller read) apart, and the plant in its config."""
    import json

    from traj_vln_mj.run import main

    out = tmp_path / "run"
    argv = ["plain_room", "--episode", "plain_0", "--plant", "response", "--no-video"]
    assert main([*argv, "--out", str(out)]) == 0
    episode = json.loads((out / "episode.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["sr"] == 1.0
    assert episode["config"]["run"]["plant"] == "response"
    poses = np.array(episode["poses"]["values"])
    odom = np.array(episode["odometry"]["values"])
    np.testing.assert_array_equal(poses[:, 0], odom[:, 0])
    gap = np.linalg.norm(poses[:, 1:3] - odom[:, 1:3], axis=1)
    assert gap[0] == 0.0 and 1e-3 < gap[-1] < 0.5
    assert len(episode["twists"]["values"]) == len(poses) - 1
