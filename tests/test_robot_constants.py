"""The robot constants module against the bundled MJCF; the MJCF against the official numbers."""

# ruff: noqa: N802 - transforms are named a_T_b (docs/architecture.md)

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from traj_vln_mj.geometry import CAMLINK_T_CAM, invert_transform, make_transform, rpy_to_matrix
from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH, DEFAULT_ROBOT_XML, G1, load_mounts, robot_spec
from traj_vln_mj.robot.model import world_T_body_mujoco


@pytest.fixture(scope="module")
def raw() -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The bundled MJCF as written, at its zero pose (pelvis at the official 0.793 m)."""
    model = mujoco.MjModel.from_xml_path(str(DEFAULT_ROBOT_XML))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return model, data


def _pelvis_T(model: mujoco.MjModel, data: mujoco.MjData, body: str) -> np.ndarray:
    world_T_pelvis = world_T_body_mujoco(data, model.body(G1.ROOT_BODY).id)
    return invert_transform(world_T_pelvis) @ world_T_body_mujoco(data, model.body(body).id)


def test_every_name_exists(raw):
    model, _ = raw
    bodies = [model.body(i).name for i in range(1, model.nbody)]
    assert bodies == list(G1.BODY_NAMES)
    hinges = [model.joint(i).name for i in range(model.njnt) if model.jnt_type[i] != 0]
    assert hinges == list(G1.JOINT_NAMES)
    assert model.joint(G1.FREE_JOINT).type == mujoco.mjtJoint.mjJNT_FREE
    assert model.jnt_bodyid[model.joint(G1.FREE_JOINT).id] == model.body(G1.ROOT_BODY).id
    for site in G1.SITE_NAMES:
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site) >= 0, site
    assert set(G1.JOINT_LIMITS) == set(G1.JOINT_NAMES)
    assert set(G1.STAND_JOINT_POSITIONS) <= set(G1.JOINT_NAMES)
    assert sorted(G1.LEG_JOINTS + G1.WAIST_JOINTS + G1.ARM_JOINTS) == sorted(G1.JOINT_NAMES)
    assert len(G1.JOINT_NAMES) == 29 and len(G1.BODY_NAMES) == 30
    assert model.ncam == 0  # cameras come from the mounts only


def test_joint_limits_match(raw):
    model, _ = raw
    for name, (lo, hi) in G1.JOINT_LIMITS.items():
        j = model.joint(name)
        assert model.jnt_limited[j.id], name
        np.testing.assert_allclose(model.jnt_range[j.id], (lo, hi), atol=1e-9, err_msg=name)


def test_stand_keyframe_matches_constants_and_feet_touch_floor(raw):
    model, _ = raw
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(G1.STAND_KEYFRAME).id)
    mujoco.mj_kinematics(model, data)
    assert data.qpos[2] == pytest.approx(G1.STAND_PELVIS_HEIGHT)
    for name in G1.JOINT_NAMES:
        expected = G1.STAND_JOINT_POSITIONS.get(name, 0.0)
        assert data.qpos[model.joint(name).qposadr[0]] == pytest.approx(expected), name
    for side in ("left", "right"):
        gid = model.geom(f"{side}_foot_collision").id
        rot = data.geom_xmat[gid].reshape(3, 3)
        corners = [
            data.geom_xpos[gid] + rot @ (model.geom_size[gid] * np.array([sx, sy, sz]))
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (-1, 1)
        ]
        zs = np.array([c[2] for c in corners])
        assert zs.min() == pytest.approx(0.0, abs=5e-4), side  # sole on the floor
        assert np.ptp(np.sort(zs)[:4]) < 1e-6, side  # and flat
        assert data.site(f"{side}_foot").xpos[2] == pytest.approx(0.0, abs=5e-4)


def test_zero_pose_frames_match_official(raw):
    """Official chain: pelvis -> waist_yaw (0,0,0) -> waist_roll (-0.0039635,0,0.044) -> torso."""
    model, data = raw
    assert data.xpos[model.body(G1.ROOT_BODY).id][2] == pytest.approx(G1.ZERO_POSE_PELVIS_HEIGHT)
    np.testing.assert_allclose(_pelvis_T(model, data, "waist_yaw_link"), np.eye(4), atol=1e-3)
    expected = make_transform(np.eye(3), G1.PELVIS_P_WAIST_ROLL)
    np.testing.assert_allclose(_pelvis_T(model, data, "waist_roll_link"), expected, atol=1e-3)
    np.testing.assert_allclose(_pelvis_T(model, data, G1.TORSO_BODY), expected, atol=1e-3)
    # d435_link reference site: position to 1 mm, orientation the official rpy
    world_T_pelvis = world_T_body_mujoco(data, model.body(G1.ROOT_BODY).id)
    sid = model.site("d435_link").id
    world_T_d435 = make_transform(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])
    pelvis_T_d435 = invert_transform(world_T_pelvis) @ world_T_d435
    np.testing.assert_allclose(pelvis_T_d435[:3, 3], G1.PELVIS_P_D435, atol=1e-3)
    np.testing.assert_allclose(pelvis_T_d435[:3, :3], rpy_to_matrix(G1.D435_RPY), atol=1e-6)


def test_head_mount_is_the_official_d435(raw):
    """The default head camera's site (optical frame) sits on d435_link at the zero pose."""
    mounts = load_mounts(DEFAULT_MOUNTS_PATH)
    head = mounts[G1.HEAD_CAMERA]
    assert head.parent == G1.D435_PARENT
    np.testing.assert_allclose(head.parent_T_camlink[:3, 3], G1.D435_XYZ, atol=1e-12)
    np.testing.assert_allclose(head.parent_T_camlink[:3, :3], rpy_to_matrix(G1.D435_RPY))
    assert (head.intrinsics.fx, head.intrinsics.fy) == (613.8, 613.9)
    assert (head.intrinsics.cx, head.intrinsics.cy) == (317.1, 248.8)
    model = robot_spec(mounts).compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)  # qpos0: the zero pose
    world_T_pelvis = world_T_body_mujoco(data, model.body(G1.ROOT_BODY).id)
    sid = model.site("head_cam").id
    world_T_cam = make_transform(data.site_xmat[sid].reshape(3, 3), data.site_xpos[sid])
    pelvis_T_cam = invert_transform(world_T_pelvis) @ world_T_cam
    np.testing.assert_allclose(pelvis_T_cam[:3, 3], G1.PELVIS_P_D435, atol=1e-3)
    expected_rot = rpy_to_matrix(G1.D435_RPY) @ CAMLINK_T_CAM[:3, :3]
    np.testing.assert_allclose(pelvis_T_cam[:3, :3], expected_rot, atol=1e-6)
    # 47.6 degrees down: the optical axis points forward and down
    axis = pelvis_T_cam[:3, 2]
    assert np.degrees(np.arctan2(-axis[2], axis[0])) == pytest.approx(47.6, abs=0.05)


def test_g1_is_a_namespace():
    with pytest.raises(TypeError):
        G1()
