"""The holosoma velocity policy's interface: observation layout, gait phase, PD torques, names."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from traj_vln_mj.control import locomotion
from traj_vln_mj.control.locomotion import (
    DEFAULT_JOINT_POSITIONS,
    OBSERVATION_TERMS,
    GaitPhase,
    LocomotionConfig,
    LocomotionController,
    LocomotionPolicyError,
    PolicyMetadata,
    build_observation,
    parse_metadata,
)
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import quat_wxyz_to_matrix
from traj_vln_mj.robot import DEFAULT_ROBOT_XML, G1, attach_robot
from traj_vln_mj.robot.physics_model import EFFORT_LIMITS_NM, make_physics_ready


class FakePolicy:
    """A policy with the real metadata layout that answers a fixed action."""

    def __init__(self, names=G1.JOINT_NAMES, action=None) -> None:
        n = len(names)
        self.metadata = PolicyMetadata(
            tuple(names), np.full(n, 40.0), np.full(n, 2.0), {"lin_vel_x": (-1.0, 1.0)}
        )
        self.action = np.zeros(n) if action is None else np.asarray(action, float)
        self.seen: list[np.ndarray] = []

    def __call__(self, obs):
        self.seen.append(np.asarray(obs))
        return self.action.copy()


def _model(robot_xml=None) -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    attach_robot(spec, {}, robot_xml)
    make_physics_ready(spec)
    return spec.compile()


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return _model()


def test_observation_terms_are_concatenated_alphabetically():
    """Each term filled with its own marker lands at its alphabetical offset (100 values)."""
    sizes = dict(OBSERVATION_TERMS)
    terms = {name: np.full(size, float(k)) for k, (name, size) in enumerate(OBSERVATION_TERMS)}
    obs = build_observation(terms)
    assert obs.shape == (100,)
    offset = 0
    expected_order = [
        "actions",
        "base_ang_vel",
        "command_ang_vel",
        "command_lin_vel",
        "cos_phase",
        "dof_pos",
        "dof_vel",
        "projected_gravity",
        "sin_phase",
    ]
    for name in expected_order:
        np.testing.assert_array_equal(obs[offset : offset + sizes[name]], terms[name])
        offset += sizes[name]
    assert offset == 100
    with pytest.raises(ConfigError, match="'sin_phase' is missing"):
        build_observation({k: v for k, v in terms.items() if k != "sin_phase"})
    with pytest.raises(ConfigError, match="'actions' has 3 values, not 29"):
        build_observation({**terms, "actions": np.zeros(3)})


def test_gait_phase_advances_wraps_stands_and_restarts():
    phase = GaitPhase(LocomotionConfig())
    step = 2 * math.pi / 50
    p = phase.step((0.3, 0.0), 0.0)
    np.testing.assert_allclose(p, [step, math.pi + step - 2 * math.pi])  # right wraps to -pi+
    for _ in range(49):
        p = phase.step((0.3, 0.0), 0.0)
    np.testing.assert_allclose(np.cos(p), [1.0, -1.0], atol=1e-9)  # one full cycle
    assert np.all((p >= -math.pi) & (p < math.pi))
    np.testing.assert_array_equal(phase.step((0.005, 0.005), 0.009), [math.pi, math.pi])
    np.testing.assert_array_equal(phase.step((0.0, 0.0), 0.0), [math.pi, math.pi])
    # first moving step after standing restarts at [0, pi] (no advance); then advances
    np.testing.assert_array_equal(phase.step((0.0, 0.0), 0.5), [0.0, math.pi])
    np.testing.assert_allclose(phase.step((0.0, 0.0), 0.5), [step, step - math.pi])


def test_controller_observation_reads_body_frame_state(model):
    """Tilted, spinning pelvis: angular velocity in the body frame x 0.25, gravity in the body
    frame, joint positions minus the default pose, joint velocities x 0.05, command, last action."""
    policy = FakePolicy(action=np.linspace(-1, 1, 29))
    ctl = LocomotionController(model, policy)
    data = mujoco.MjData(model)
    q = ctl.free_qpos_address
    quat = np.array([math.cos(0.2), math.sin(0.2) * 0.6, math.sin(0.2) * 0.8, 0.0])
    data.qpos[q + 3 : q + 7] = quat
    data.qvel[3:6] = (0.4, -0.8, 1.2)  # free joint angular velocity: body frame in MuJoCo
    knee = model.joint("left_knee_joint")
    data.qpos[model.jnt_qposadr[knee.id]] = 1.0
    data.qvel[model.jnt_dofadr[knee.id]] = 2.0
    ctl.set_command(0.3, -0.1, 0.5)
    ctl.policy_step(data)  # sets the last action
    obs = ctl.observation(data, np.array([0.1, 0.2]))
    np.testing.assert_allclose(obs[0:29], policy.action)
    np.testing.assert_allclose(obs[29:32], np.array([0.4, -0.8, 1.2]) * 0.25)
    assert obs[32] == pytest.approx(0.5)
    np.testing.assert_allclose(obs[33:35], (0.3, -0.1))
    np.testing.assert_allclose(obs[35:37], np.cos([0.1, 0.2]))
    k = G1.JOINT_NAMES.index("left_knee_joint")
    assert obs[37 + k] == pytest.approx(1.0 - DEFAULT_JOINT_POSITIONS["left_knee_joint"])
    assert obs[66 + k] == pytest.approx(2.0 * 0.05)
    gravity = quat_wxyz_to_matrix(quat).T @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(obs[95:98], gravity, atol=1e-12)
    np.testing.assert_allclose(obs[98:100], np.sin([0.1, 0.2]))


def test_targets_and_pd_torques_are_clipped_and_follow_the_state(model):
    """Target = default + 0.25 action; torque = kp (target - q) - kd qdot, recomputed from the
    current state, clipped to the effort limits; commands clipped to the policy's ranges."""
    action = np.zeros(29)
    action[0] = 400.0  # clipped to 100 -> target offset 25 rad
    action[3] = -2.0
    ctl = LocomotionController(model, FakePolicy(action=action))
    data = mujoco.MjData(model)
    ctl.write_default_pose(data)
    target = ctl.policy_step(data)
    assert ctl.last_action[0] == 100.0
    assert target[0] == pytest.approx(DEFAULT_JOINT_POSITIONS[G1.JOINT_NAMES[0]] + 25.0)
    assert target[3] == pytest.approx(DEFAULT_JOINT_POSITIONS[G1.JOINT_NAMES[3]] - 0.5)
    tau = ctl.torques(data)
    assert tau[0] == pytest.approx(EFFORT_LIMITS_NM[G1.JOINT_NAMES[0]])  # clipped
    assert tau[3] == pytest.approx(40.0 * -0.5)
    knee = model.jnt_dofadr[model.joint(G1.JOINT_NAMES[3]).id]
    data.qvel[knee] = 1.5
    assert ctl.torques(data)[3] == pytest.approx(40.0 * -0.5 - 2.0 * 1.5)
    ctl.apply_torques(data)
    assert data.ctrl[model.actuator(G1.JOINT_NAMES[3]).id] == pytest.approx(-23.0)
    np.testing.assert_allclose(ctl.set_command(3.0, -2.0, 0.2), (1.0, -1.0, 0.2))


def test_policy_joints_missing_from_robot_are_listed(tmp_path):
    text = DEFAULT_ROBOT_XML.read_text()
    text = text.replace('"left_knee_joint"', '"left_knee_hinge"')
    text = text.replace('"waist_pitch_joint"', '"waist_pitch_hinge"')
    path = tmp_path / "renamed.xml"
    path.write_text(text)
    spec = mujoco.MjSpec.from_file(str(path))
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    model = spec.compile()
    with pytest.raises(LocomotionPolicyError, match="missing: left_knee_joint, waist_pitch_joint"):
        LocomotionController(model, FakePolicy())


def test_missing_policy_package_says_how_to_install(monkeypatch):
    monkeypatch.setattr(locomotion, "_POLICY_PACKAGE", "holosoma_inference_not_installed")
    with pytest.raises(LocomotionPolicyError) as err:
        locomotion.policy_resource()
    message = str(err.value)
    assert "pip install --no-deps holosoma-inference==0.1.3" in message
    assert "\n" not in message


def test_metadata_parsing_refuses_inconsistent_files():
    meta = {"dof_names": '["a", "b"]', "kp": "[1, 2]", "kd": "[1]"}
    with pytest.raises(LocomotionPolicyError, match="2, 2, 1 entries"):
        parse_metadata(meta)
    with pytest.raises(LocomotionPolicyError, match="needs JSON dof_names"):
        parse_metadata({"kp": "[1]"})


def test_packaged_policies_load_and_answer():
    """Both shipped ONNX files: 100 inputs, 29 finite outputs, the G1 joint order."""
    pytest.importorskip("onnxruntime")
    for name in locomotion.PolicyName:
        try:
            policy = locomotion.OnnxPolicy(name)
        except LocomotionPolicyError as err:
            pytest.skip(str(err))
        assert policy.observation_size == 100
        assert policy.metadata.dof_names == G1.JOINT_NAMES
        action = policy(np.zeros(100))
        assert action.shape == (29,) and np.all(np.isfinite(action))


def test_require_policy_reports_a_missing_onnxruntime(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "onnxruntime" else real(n, *a)
    )
    with pytest.raises(LocomotionPolicyError, match=r'pip install -e "\.\[physics\]"'):
        locomotion.require_policy()


def test_eval_refuses_physics_without_the_policy_package(monkeypatch, tmp_path, capsys):
    """Bad input before any episode runs: exit 2, the install command, nothing written."""
    from traj_vln_mj.eval.__main__ import main
    from traj_vln_mj.outcomes import BAD_INPUT_EXIT

    monkeypatch.setattr(locomotion, "_POLICY_PACKAGE", "holosoma_inference_not_installed")
    out = tmp_path / "eval"
    code = main(["plain_room", "--plant", "physics", "--out", str(out), "--no-progress"])
    assert code == BAD_INPUT_EXIT
    assert "pip install --no-deps holosoma-inference==0.1.3" in capsys.readouterr().err
    assert not out.exists()
