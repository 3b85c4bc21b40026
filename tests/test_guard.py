"""``--guard off``: nothing keeps the robot off obstacles before contact. The footprint's contact
geometry, the kinematic and response plants stopping at furniture (no sliding) with a contact
event, the physics plant colliding with obstacle boxes and tripping over a kerb, and the events in
``episode.json`` and ``episode.rrd``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from traj_vln_mj.control.follower import FollowerConfig, WaypointFollower
from traj_vln_mj.control.guard import ContactFootprint, ContactLog, Guard, parse_guard
from traj_vln_mj.errors import ConfigError

RES = 0.05


def _one_cell(x: float, y: float) -> ContactFootprint:
    """A 100 x 100 grid of 0.05 m cells, origin (0, 0), one blocked cell centred at (x, y)."""
    blocked = np.zeros((100, 100), bool)
    blocked[round(y / RES), round(x / RES)] = True
    return ContactFootprint(blocked, origin=np.zeros(2), resolution=RES, radius=0.25)


def test_the_footprint_touches_a_cell_within_its_radius_of_the_cells_square():
    fp = _one_cell(2.0, 2.0)  # the square [1.975, 2.025]^2
    assert fp.overlaps(np.array([2.0 - 0.025 - 0.249, 2.0]))
    assert not fp.overlaps(np.array([2.0 - 0.025 - 0.251, 2.0]))
    # diagonal: the distance to the square's corner counts (not to the cell centre)
    d = 0.25 / math.sqrt(2) - 0.002
    assert fp.overlaps(np.array([2.025 + d, 2.025 + d]))
    assert not fp.overlaps(np.array([2.025 + d + 0.004, 2.025 + d + 0.004]))
    assert fp.overlaps(np.array([-1.0, 2.0]))  # off the grid: no floor


def test_a_move_into_a_cell_stops_before_contact_on_its_own_line():
    """A bump: the move ends at the last quarter-cell sub-step free of contact, on the straight
    line of the move (no sliding), and says it ended in contact."""
    fp = _one_cell(2.0, 2.0)
    start, end = np.array([1.0, 1.9]), np.array([3.0, 2.1])  # grazing the cell at a slant
    move = fp.move(start, end)
    assert move.contact and not fp.overlaps(move.xy)
    (a, b), (c, d) = end - start, move.xy - start
    assert abs(a * d - b * c) < 1e-9  # on the line
    step = np.linalg.norm(end - start) / math.ceil(np.linalg.norm(end - start) / (RES / 4))
    assert fp.overlaps(move.xy + (end - start) / np.linalg.norm(end - start) * step * 1.0001)
    free = fp.move(np.array([1.0, 1.0]), np.array([1.5, 1.0]))
    assert not free.contact and np.allclose(free.xy, (1.5, 1.0))


def test_contact_events_are_onsets():
    log = ContactLog()
    for t, touching in enumerate([False, True, True, False, True, True, True]):
        log.update(touching, float(t))
    assert log.times == [1.0, 4.0]


def test_guard_values_parse_and_a_bad_one_names_the_valid():
    assert parse_guard("off") is Guard.OFF and parse_guard(True) is Guard.ON
    with pytest.raises(ConfigError, match="on, off"):
        parse_guard("maybe")


# -- the kinematic and response plants in plain_room ----------------------------------------------

#: plain_room's large box spans x 2.4-3.6, y 4.2-4.8; from (2.6, 1) a follower heading for
#: (3.4, 5.4) walks into it at a slant (guard on, the grid slides it along the box's face).
START = np.array([2.6, 1.0, math.atan2(4.4, 0.8)])
THROUGH_BOX = np.array([[3.4, 5.4]])
BOX_NEAR_Y = 4.2


def _on_the_line(y: float) -> float:
    """x of the straight start-to-target line at ``y``."""
    return 2.6 + 0.8 * (y - 1.0) / 4.4


@pytest.fixture(scope="module")
def plain_room():
    from traj_vln_mj.scene import load_scene

    return load_scene("plain_room")


def _drive(plant, seconds: float = 14.0):
    follower = WaypointFollower(FollowerConfig())
    follower.set_waypoints(THROUGH_BOX)
    plant.reset(START)
    for _ in range(round(seconds / follower.config.dt)):
        twist = follower.step(plant.odometry())
        if twist is None:
            break
        plant.apply(twist, follower.config.dt)
    return plant.true_pose2d()


@pytest.mark.parametrize("kind", ["kinematic", "response"])
def test_guard_off_stops_at_the_furniture_with_a_contact_event(plain_room, kind):
    """Guard off: the robot stops where its 0.25 m footprint meets the box (within a cell), on
    its line (no sliding; the response plant's odometry drift allows a few cm), with one contact
    event; guard on it never touches: the grid slides it along the face, with no contact event."""
    from traj_vln_mj.world import build_world

    world = build_world(plain_room, plant=kind, guard="off")
    try:
        x, y, _ = _drive(world.plant)
        times = world.plant.contact_times
    finally:
        world.close()
    radius = plain_room.walkable.robot_radius
    assert BOX_NEAR_Y - radius - 2 * RES < y < BOX_NEAR_Y - radius
    assert abs(x - _on_the_line(y)) < 0.08
    assert len(times) == 1 and 4.0 < times[0] < 14.0
    world = build_world(plain_room, plant=kind, guard="on")
    try:
        x_on, y_on, _ = _drive(world.plant)
        assert world.plant.contact_times == [] and world.plant.collisions > 0
    finally:
        world.close()
    assert x_on - _on_the_line(y_on) > 0.2  # slid along the face


def test_an_episode_records_contacts_in_episode_json_and_rrd(plain_room, tmp_path):
    """A follower that drifts left (+0.3 m/s sideways on every twist) into the room's furniture
    and walls: contact_times in the result, episode.json and episode.rrd's events."""
    pytest.importorskip("rerun")
    from tests.test_rerun_log import _seconds, column, read_rrd
    from traj_vln_mj.control.follower import Twist
    from traj_vln_mj.episode import EpisodeConfig, run_episode
    from traj_vln_mj.planners import make_planner
    from traj_vln_mj.viz.rerun_log import EpisodeRecording
    from traj_vln_mj.world import build_world

    world = build_world(plain_room, guard="off")
    apply = world.plant.apply
    world.plant.apply = lambda t, dt: apply(Twist(t.vx, t.vy + 0.3, t.wz), dt)
    try:
        recording = EpisodeRecording(tmp_path / "run" / "episode.rrd", world)
        result = run_episode(
            world,
            make_planner("teacher"),
            EpisodeConfig(max_calls=8),
            episode=plain_room.episodes[0],
            out_dir=tmp_path / "run",
            video=False,
            on_call=recording.on_call,
        )
        path = recording.finish(result)
    finally:
        world.close()
    assert result.contact_times
    saved = json.loads((tmp_path / "run" / "episode.json").read_text())
    assert saved["contact_times"] == pytest.approx(result.contact_times)
    events = read_rrd(path)["/events"]
    texts = [v[0] for v in column(events, "TextLog:text")]
    assert texts.count("contact") == len(result.contact_times)
    times = [t for rb in events for t in rb.column("sim_time").to_pylist() if t is not None]
    for t in result.contact_times:
        assert any(abs(_seconds(x) - t) < 1e-6 for x in times)


# -- the physics plant ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy():
    pytest.importorskip("onnxruntime")
    from traj_vln_mj.control.locomotion import LocomotionPolicyError, OnnxPolicy

    try:
        return OnnxPolicy()
    except LocomotionPolicyError as err:
        pytest.skip(str(err))


def _physics(policy, top: float, *, guard: bool = False):
    """A flat floor with an obstacle strip 0.2 m deep across x 1.0-1.2, ``top`` m high."""
    import mujoco

    from traj_vln_mj.control.physics import PhysicsPlant, PhysicsPlantConfig
    from traj_vln_mj.robot import attach_robot
    from traj_vln_mj.robot.physics_model import add_obstacle_boxes, make_physics_ready

    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[60, 60, 0.1])
    blocked = np.zeros((80, 80), bool)
    blocked[:, 40:44] = True
    origin = np.array([1.0 - 40 * RES + RES / 2, -2.0])
    add_obstacle_boxes(spec, blocked, origin_xy=origin, resolution=RES, z_range=(0.0, top))
    attach_robot(spec, {})
    make_physics_ready(spec)
    model = spec.compile()
    config = PhysicsPlantConfig(grid_guard=guard)
    return PhysicsPlant(model, mujoco.MjData(model), None, config=config, policy=policy)


def _walk_at(plant, goal_x: float, seconds: float) -> list:
    follower = WaypointFollower(FollowerConfig())
    follower.set_waypoints(np.array([[goal_x, 0.0]]))
    plant.reset(np.zeros(3))
    steps = []
    for _ in range(round(seconds / follower.config.dt)):
        twist = follower.step(plant.odometry())
        if twist is None:
            break
        steps.append(plant.apply(twist, follower.config.dt))
        if steps[-1].fell:
            break
    return steps


def test_physics_guard_off_walks_into_a_wall_with_a_contact_event(policy):
    """A follower heading 3 m ahead through a 1.4 m wall: the body touches it (a contact event
    once it is within reach) and stays in front of it."""
    plant = _physics(policy, 1.4)
    steps = _walk_at(plant, 3.0, 6.0)
    assert plant.contact_times and plant.contact_times[0] > 1.0
    assert plant.true_pose2d()[0] < 1.0 and not steps[-1].fell


def test_physics_guard_off_trips_over_a_kerb(policy):
    """A 0.15 m kerb across the path: the walking robot catches a foot on it and falls."""
    plant = _physics(policy, 0.15)
    steps = _walk_at(plant, 3.0, 6.0)
    assert plant.contact_times and steps[-1].fell
    assert plant.contact_times[0] < plant.time
