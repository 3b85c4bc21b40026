"""Test session set-up: choose the headless GL backend before any test module imports mujoco."""

import traj_vln_mj  # noqa: F401  (sets MUJOCO_GL / PYOPENGL_PLATFORM; see traj_vln_mj.gl)
