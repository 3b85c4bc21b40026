"""Headless GL backend selection."""

import os
import subprocess
import sys

import pytest

from traj_vln_mj import gl
from traj_vln_mj.errors import RenderBackendError

RENDER = (
    'm = mujoco.MjModel.from_xml_string(\'<mujoco><worldbody><geom size=".1"/></worldbody>'
    "</mujoco>'); r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); "
    "print(r.render().shape, os.environ['MUJOCO_GL'])"
)


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**clean, **env},
        timeout=60,
    )


@pytest.mark.parametrize("order", ["import traj_vln_mj, mujoco", "import mujoco, traj_vln_mj"])
def test_renders_headless_whatever_the_import_order(order):
    """The backend is chosen at the first renderer; a mujoco imported first is re-bound."""
    out = _python(
        f"import os; {order}; import traj_vln_mj.gl; traj_vln_mj.gl.require_backend(); {RENDER}"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["(8,", "8,", "3)", "egl"]


def test_a_user_choice_is_respected():
    out = _python(
        "import os, traj_vln_mj.gl; traj_vln_mj.gl.require_backend(); "
        "print(os.environ['MUJOCO_GL'])",
        MUJOCO_GL="osmesa",
    )
    assert out.stdout.strip() == "osmesa"


def test_no_backend_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setitem(gl._PROBES, "egl", lambda: False)
    monkeypatch.setitem(gl._PROBES, "osmesa", lambda: False)
    with pytest.raises(RenderBackendError, match="egl.*osmesa"):
        gl.require_backend()
