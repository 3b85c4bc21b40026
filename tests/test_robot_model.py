"""robot_spec, attach_robot, RobotState (and its body state) and the alternative robot_xml path."""

# ruff: noqa: N802 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from traj_vln_mj.errors import RobotModelError, UnknownNameError
from traj_vln_mj.geometry import (
    MJCAM_T_CAM,
    invert_transform,
    make_transform,
    rot_z,
    world_T_base_from_pose2d,
)
from traj_vln_mj.robot import (
    DEFAULT_ROBOT_XML,
    G1,
    RobotState,
    attach_robot,
    load_mounts,
    robot_spec,
)
from traj_vln_mj.robot.model import world_T_body_mujoco

# MuJoCo repeats, at every compile of a scene with the unprefixed robot, that an empty attach prefix
# "may prevent the model from being saved"; traj_vln_mj.robot silences it, pytest resets filters.
pytestmark = pytest.mark.filterwarnings("ignore:Attaching a spec with an empty prefix")


@pytest.fixture(scope="module")
def mounts():
    return load_mounts()


@pytest.fixture(scope="module")
def robot(mounts):
    model = robot_spec(mounts).compile()
    return RobotState(model, mujoco.MjData(model))


def _world_T_site(data: mujoco.MjData, model: mujoco.MjModel, name: str) -> np.ndarray:
    sid = model.site(name).id
    return make_transform(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])


def test_spec_has_camera_and_optical_site_per_mount(mounts, robot):
    model, data = robot.model, robot.data
    assert robot.camera_names == ("head", "neck")
    robot.set_base_pose2d(0.3, -0.2, 0.4)
    for name, mount in mounts.items():
        cam = model.camera(name)
        assert model.cam_bodyid[cam.id] == model.body(mount.parent).id
        site = model.site(f"{name}_cam")
        assert model.site_bodyid[site.id] == model.body(mount.parent).id
        # the site frame IS the optical frame of the camera
        np.testing.assert_allclose(
            _world_T_site(data, model, f"{name}_cam"), robot.world_T_cam(name), atol=1e-12
        )
        # and both equal parent body pose @ the mount (to the 6-digit MJCF rounding)
        world_T_parent = world_T_body_mujoco(data, model.body(mount.parent).id)
        np.testing.assert_allclose(
            robot.world_T_cam(name), world_T_parent @ mount.parent_T_cam, atol=2e-6
        )
        mjcam = make_transform(data.cam_xmat[cam.id].reshape(3, 3), data.cam_xpos[cam.id])
        np.testing.assert_allclose(mjcam @ MJCAM_T_CAM, robot.world_T_cam(name), atol=1e-15)
        k = mount.intrinsics
        np.testing.assert_array_equal(model.cam_resolution[cam.id], (k.width, k.height))


def test_set_base_pose2d_and_world_T_base(robot):
    robot.set_base_pose2d(1.5, -2.0, 2.0, floor_z=0.25)
    pelvis = robot.world_T_pelvis()
    assert pelvis[2, 3] == pytest.approx(0.25 + G1.STAND_PELVIS_HEIGHT)
    np.testing.assert_allclose(pelvis[:3, :3], rot_z(2.0), atol=1e-12)
    expected = world_T_base_from_pose2d(1.5, -2.0, 2.0)
    expected[2, 3] = 0.25
    np.testing.assert_allclose(robot.world_T_base(), expected, atol=1e-12)
    x, y, yaw = robot.base_pose2d()
    assert (x, y, yaw) == pytest.approx((1.5, -2.0, 2.0))
    # joints at the stand pose
    for name in G1.JOINT_NAMES:
        adr = robot.model.joint(name).qposadr[0]
        assert robot.data.qpos[adr] == pytest.approx(G1.STAND_JOINT_POSITIONS.get(name, 0.0))
    # base_T_cam does not depend on the planar pose or the floor height
    a = robot.base_T_cam("head")
    robot.set_base_pose2d(-3.0, 4.0, -1.0)
    np.testing.assert_allclose(robot.base_T_cam("head"), a, atol=1e-12)
    # the head camera is ~1.26 m above the floor, 47.6 degrees down, ahead of the pelvis
    assert a[2, 3] == pytest.approx(G1.STAND_PELVIS_HEIGHT + 0.47387, abs=1e-3)
    assert a[0, 3] == pytest.approx(0.05366, abs=1e-3)


def test_set_joint_positions(robot):
    robot.set_base_pose2d(0.0, 0.0, 0.0)
    before = robot.base_T_cam("neck")
    robot.set_joint_positions({"waist_yaw_joint": 0.3})
    after = robot.base_T_cam("neck")
    # the torso turns by the waist yaw about the waist axis: the camera turns by 0.3 rad
    rel = before[:3, :3].T @ after[:3, :3]
    assert math.acos(np.clip((np.trace(rel) - 1) / 2, -1, 1)) == pytest.approx(0.3)
    # the held joint pose survives a new base pose
    robot.set_base_pose2d(1.0, 1.0, 0.0)
    np.testing.assert_allclose(robot.base_T_cam("neck"), after, atol=1e-12)
    assert robot.joint_positions()["waist_yaw_joint"] == 0.3
    with pytest.raises(UnknownNameError) as info:
        robot.set_joint_positions({"neck_joint": 0.1})
    assert "neck_joint" in str(info.value) and "waist_pitch_joint" in str(info.value)
    robot.set_joint_positions({"waist_yaw_joint": 0.0})


def test_unknown_camera_lists_cameras(robot):
    with pytest.raises(UnknownNameError) as info:
        robot.world_T_cam("wrist")
    assert "head" in str(info.value) and "neck" in str(info.value)
    with pytest.raises(UnknownNameError):
        robot.base_T_cam("wrist")


def test_body_state_reads_the_held_pose(robot):
    """The body state a plant reports: joint positions, an upright pelvis at its height above
    the floor (floor_z 0.1 m)."""
    robot.set_joint_positions({"waist_pitch_joint": 0.2})
    robot.set_base_pose2d(0.7, 0.1, -0.6, floor_z=0.1, pelvis_height=0.77)
    body = robot.body_state()
    assert body.joint_positions["waist_pitch_joint"] == pytest.approx(0.2)
    assert set(body.joint_positions) == set(G1.JOINT_NAMES)
    assert body.pelvis_height == pytest.approx(0.77, abs=1e-12)
    assert (body.pelvis_roll, body.pelvis_pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    robot.set_joint_positions({"waist_pitch_joint": 0.0})


def test_attach_robot_into_a_scene(mounts):
    world = mujoco.MjSpec()
    world.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    box = world.worldbody.add_body(name="box", pos=[2.0, 0.0, 0.25])
    box.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.25, 0.25, 0.25])
    attach_robot(world, mounts)
    model = world.compile()
    assert model.camera("head").id >= 0 and model.site("neck_cam").id >= 0
    assert model.key(G1.STAND_KEYFRAME).id >= 0
    data = mujoco.MjData(model)
    state = RobotState(model, data)
    state.set_base_pose2d(0.5, 0.5, 0.3)
    alone = robot_spec(mounts).compile()
    ref = RobotState(alone, mujoco.MjData(alone))
    ref.set_base_pose2d(0.5, 0.5, 0.3)
    for name in mounts:
        np.testing.assert_allclose(state.world_T_cam(name), ref.world_T_cam(name), atol=1e-12)
    # the stand keyframe of the scene stands the robot at the origin
    mujoco.mj_resetDataKeyframe(model, data, model.key(G1.STAND_KEYFRAME).id)
    mujoco.mj_kinematics(model, data)
    assert data.body("pelvis").xpos[2] == pytest.approx(G1.STAND_PELVIS_HEIGHT)
    # a second robot clashes unless prefixed
    with pytest.raises(RobotModelError, match="prefix"):
        attach_robot(world, mounts)
    attach_robot(world, mounts, prefix="g1b/")
    model2 = world.compile()
    other = RobotState(model2, mujoco.MjData(model2), prefix="g1b/")
    assert other.camera_names == ("head", "neck")
    assert model2.camera("g1b/head").id >= 0


def test_attach_does_not_write_mujoco_log(mounts, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    world = mujoco.MjSpec()
    attach_robot(world, mounts)
    world.compile()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def _without_body(tmp_path, body: str):
    spec = mujoco.MjSpec.from_file(str(DEFAULT_ROBOT_XML))
    spec.delete(spec.body(body))
    path = tmp_path / "g1_broken.xml"
    path.write_text(spec.to_xml())
    return path


def test_alternative_robot_xml(tmp_path, mounts):
    # an unchanged copy elsewhere works
    copy = tmp_path / "g1_copy.xml"
    copy.write_text(DEFAULT_ROBOT_XML.read_text())
    model = robot_spec(mounts, robot_xml=copy).compile()
    assert model.ncam == 2
    # a copy without a body names it (and the joints that went with it)
    path = _without_body(tmp_path, "left_wrist_yaw_link")
    with pytest.raises(RobotModelError) as info:
        robot_spec(mounts, robot_xml=path)
    msg = str(info.value)
    assert "missing bodies: left_wrist_yaw_link" in msg and "left_wrist_yaw_joint" in msg
    assert str(path) in msg
    # removing the mount's parent names it too
    path = _without_body(tmp_path, "torso_link")
    with pytest.raises(RobotModelError, match="torso_link"):
        robot_spec(mounts, robot_xml=path)
    with pytest.raises(RobotModelError, match="does not exist"):
        robot_spec(mounts, robot_xml=tmp_path / "none.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(RobotModelError, match="does not load"):
        robot_spec(mounts, robot_xml=bad)


def test_robot_xml_without_free_joint(tmp_path, mounts):
    spec = mujoco.MjSpec.from_file(str(DEFAULT_ROBOT_XML))
    spec.delete(spec.joint(G1.FREE_JOINT))
    spec.delete(spec.keys[0])  # the stand keyframe has free-joint coordinates
    path = tmp_path / "fixed.xml"
    path.write_text(spec.to_xml())
    with pytest.raises(RobotModelError, match="no free joint"):
        robot_spec(mounts, robot_xml=path)


def test_camera_name_clash(tmp_path, mounts):
    spec = mujoco.MjSpec.from_file(str(DEFAULT_ROBOT_XML))
    spec.body("torso_link").add_camera(name="head")
    path = tmp_path / "with_cam.xml"
    path.write_text(spec.to_xml())
    with pytest.raises(RobotModelError, match="already has a camera named 'head'"):
        robot_spec(mounts, robot_xml=path)


def test_mount_rounding_is_tiny(mounts, robot):
    """The 6-digit MJCF rounding of the mount pose stays below a micrometre / microradian."""
    model = robot.model
    for name, mount in mounts.items():
        sid = model.site(f"{name}_cam").id
        quat = model.site_quat[sid]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        parent_T_site = make_transform(rot.reshape(3, 3), model.site_pos[sid])
        delta = invert_transform(mount.parent_T_cam) @ parent_T_site
        assert np.abs(delta[:3, 3]).max() < 1e-6
        assert np.abs(delta[:3, :3] - np.eye(3)).max() < 2e-6
