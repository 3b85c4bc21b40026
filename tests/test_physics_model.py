"""The physics-ready G1: motors, armature, damping, timestep, friction, refusals, obstacles."""

from __future__ import annotations

import math
import re

import mujoco
import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError, RobotModelError
from traj_vln_mj.robot import DEFAULT_ROBOT_XML, G1, attach_robot
from traj_vln_mj.robot.physics_model import (
    ARMATURE_KGM2,
    EFFORT_LIMITS_NM,
    OBSTACLE_GROUP,
    OBSTACLE_PREFIX,
    PhysicsConfig,
    add_obstacle_boxes,
    check_physics_spec,
    make_physics_ready,
    obstacle_rectangles,
)


def _world(robot_xml=None, friction: float | None = None) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    floor = spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1]
    )
    if friction is not None:
        floor.friction = [friction, 0.005, 0.0001]
    attach_robot(spec, {}, robot_xml)
    return spec


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    spec = _world(friction=0.3)
    make_physics_ready(spec)
    return spec.compile()


def test_motors_armature_damping_timestep_friction(model):
    """29 motors (ctrlrange = effort limits, gain 1, no bias) on the 29 joints; per-joint armature;
    damping and friction loss 0; the world's timestep is the physics one; floor friction 1."""
    assert model.nu == 29
    for name in G1.JOINT_NAMES:
        a = model.actuator(name)
        j = model.joint(name)
        assert model.actuator_trnid[a.id, 0] == j.id
        limit = EFFORT_LIMITS_NM[name]
        np.testing.assert_allclose(model.actuator_ctrlrange[a.id], (-limit, limit))
        assert model.actuator_ctrllimited[a.id]
        assert model.actuator_gainprm[a.id, 0] == 1.0
        assert model.actuator_biastype[a.id] == mujoco.mjtBias.mjBIAS_NONE
        dof = model.jnt_dofadr[j.id]
        assert model.dof_armature[dof] == pytest.approx(ARMATURE_KGM2[name])
        assert model.dof_damping[dof] == 0.0
        assert model.dof_frictionloss[dof] == 0.0
    assert model.opt.timestep == pytest.approx(0.005)
    assert model.geom_friction[model.geom("floor").id, 0] == pytest.approx(1.0)


def test_effort_limits_and_armature_are_the_official_numbers():
    """Spot checks against the official description (facts.md), symmetric for both sides."""
    expected_effort = {"hip_pitch": 88, "hip_roll": 139, "knee": 139, "ankle_roll": 50}
    expected_effort |= {"waist_yaw": 88, "waist_pitch": 50, "elbow": 25, "wrist_yaw": 5}
    for stem, value in expected_effort.items():
        for side in ("left_", "right_") if not stem.startswith("waist") else ("",):
            assert EFFORT_LIMITS_NM[f"{side}{stem}_joint"] == value
    assert ARMATURE_KGM2["left_knee_joint"] == pytest.approx(0.025101925)
    assert ARMATURE_KGM2["waist_yaw_joint"] == pytest.approx(0.01017752)
    assert ARMATURE_KGM2["right_wrist_pitch_joint"] == pytest.approx(0.00425)
    assert set(EFFORT_LIMITS_NM) == set(ARMATURE_KGM2) == set(G1.JOINT_NAMES)


def test_policy_gains_are_armature_at_10_hz():
    """The ONNX metadata's kp / kd equal armature (2 pi 10)^2 and 4 armature (2 pi 10) (the
    policy was trained on these reflected inertias)."""
    locomotion = pytest.importorskip("traj_vln_mj.control.locomotion")
    pytest.importorskip("onnxruntime")
    try:
        policy = locomotion.OnnxPolicy()
    except locomotion.LocomotionPolicyError as err:
        pytest.skip(str(err))
    meta = policy.metadata
    assert tuple(meta.dof_names) == G1.JOINT_NAMES
    omega = 2 * math.pi * 10.0
    armature = np.array([ARMATURE_KGM2[n] for n in meta.dof_names])
    np.testing.assert_allclose(meta.kp, armature * omega**2, rtol=1e-6)
    np.testing.assert_allclose(meta.kd, 4 * armature * omega, rtol=1e-6)


def test_existing_actuators_are_replaced(tmp_path):
    """A robot MJCF that brings its own actuators (e.g. position servos) gets exactly the motors."""
    text = DEFAULT_ROBOT_XML.read_text()
    text = text.replace(
        "</mujoco>",
        '<actuator><position name="servo" joint="left_knee_joint" kp="100"/></actuator></mujoco>',
    )
    path = tmp_path / "servo.xml"
    path.write_text(text)
    spec = _world(path)
    make_physics_ready(spec)
    model = spec.compile()
    assert model.nu == 29
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "servo") == -1


def test_robot_without_foot_collision_is_refused(tmp_path):
    """Feet that cannot touch the floor: refused, naming the bodies and the reason."""
    text = DEFAULT_ROBOT_XML.read_text()
    pattern = r'name="(left|right)_foot_collision" class="g1_collision"'
    text = re.sub(pattern, r'name="\1_f" class="g1_visual"', text)
    path = tmp_path / "no_feet.xml"
    path.write_text(text)
    spec = _world(path)
    with pytest.raises(RobotModelError, match="left_ankle_roll_link.*no collision geom") as err:
        make_physics_ready(spec, source=str(path))
    assert "right_ankle_roll_link" in str(err.value)
    assert "\n" not in str(err.value)


def test_robot_without_mass_is_refused():
    """A body with neither <inertial> nor geom mass is refused before compiling."""
    spec = _world()
    body = spec.body("left_elbow_link")
    body.explicitinertial = False
    body.mass = 0.0
    for geom in body.geoms:
        geom.density = 0.0
        geom.mass = 0.0
    with pytest.raises(RobotModelError, match="bodies without mass.*left_elbow_link"):
        check_physics_spec(spec)


def test_robot_missing_joints_is_refused(tmp_path):
    text = DEFAULT_ROBOT_XML.read_text().replace("left_knee_joint", "left_knee_hinge")
    path = tmp_path / "renamed.xml"
    path.write_text(text)
    spec = mujoco.MjSpec.from_file(str(path))
    with pytest.raises(RobotModelError, match="missing joints: left_knee_joint"):
        check_physics_spec(spec, str(path))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"timestep": 0.01}, "timestep"),
        ({"decimation": 0}, "decimation"),
        ({"floor_friction": 0.3}, "friction"),
    ],
)
def test_bad_physics_config(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        PhysicsConfig(**kwargs)


def test_obstacle_rectangles_cover_the_mask_exactly():
    """Random masks: the rectangles are disjoint and their union is the mask."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        mask = rng.random((17, 23)) < 0.3
        mask[4:10, 5:15] = True
        cover = np.zeros(mask.shape, int)
        for i, j, h, w in obstacle_rectangles(mask):
            cover[i : i + h, j : j + w] += 1
        assert cover.max() <= 1
        np.testing.assert_array_equal(cover.astype(bool), mask)
    assert len(obstacle_rectangles(np.ones((30, 40), bool))) == 1


def test_obstacle_boxes_sit_on_their_cells():
    """Box geoms span the blocked cells' footprint (cell centres +- half a cell) and the z band."""
    spec = mujoco.MjSpec()
    blocked = np.zeros((10, 12), bool)
    blocked[2:5, 3:9] = True  # rows 2-4 (y), columns 3-8 (x)
    n = add_obstacle_boxes(
        spec, blocked, origin_xy=np.array([1.0, -2.0]), resolution=0.1, z_range=(0.05, 1.4)
    )
    model = spec.compile()
    assert n == 1
    g = model.geom(f"{OBSTACLE_PREFIX}0")
    lo = model.geom_pos[g.id] - model.geom_size[g.id]
    hi = model.geom_pos[g.id] + model.geom_size[g.id]
    np.testing.assert_allclose(lo, (1.0 + 0.25, -2.0 + 0.15, 0.05), atol=1e-12)
    np.testing.assert_allclose(hi, (1.0 + 0.85, -2.0 + 0.45, 1.4), atol=1e-12)
    assert model.geom_group[g.id] == OBSTACLE_GROUP
    assert model.geom_contype[g.id] and model.geom_conaffinity[g.id]
    with pytest.raises(ConfigError, match="z range"):
        add_obstacle_boxes(spec, blocked, origin_xy=np.zeros(2), resolution=0.1, z_range=(1, 1))


def test_effort_limits_match_holosomas_action_scales():
    """holosoma's G1 config lists per-joint action scales 0.25 x effort / kp: with the ONNX kp
    they give back the effort limits here (read from the installed package's source text)."""
    import ast
    import importlib.resources

    locomotion = pytest.importorskip("traj_vln_mj.control.locomotion")
    pytest.importorskip("onnxruntime")
    try:
        meta = locomotion.OnnxPolicy().metadata
        source = importlib.resources.files("holosoma_inference").joinpath(
            "config", "config_values", "robot.py"
        )
        tree = ast.parse(source.read_text())
    except (locomotion.LocomotionPolicyError, ModuleNotFoundError, FileNotFoundError) as err:
        pytest.skip(str(err))
    scales = next(
        ast.literal_eval(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Assign)
        and any(getattr(t, "id", "") == "G1_29DOF_PER_JOINT_ACTION_SCALE" for t in node.targets)
    )
    effort = np.asarray(scales) * meta.kp / 0.25
    expected = [EFFORT_LIMITS_NM[n] for n in meta.dof_names]
    np.testing.assert_allclose(effort, expected, rtol=1e-6)
