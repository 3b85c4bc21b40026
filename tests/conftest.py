"""Test session set-up: choose the headless GL backend before any test module imports mujoco
(some tests build a bare ``mujoco.Renderer``; the package itself chooses at its first renderer)."""

from traj_vln_mj import gl

gl.select_backend()
