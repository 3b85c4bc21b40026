"""traj_vln_mj: a MuJoCo testbed for Traj-VLN planners on a Unitree G1.

Importing the package chooses the headless OpenGL backend (EGL, then OSMesa) before MuJoCo is
first imported; see :mod:`traj_vln_mj.gl`.
"""

from traj_vln_mj import gl as _gl

_gl.select_backend()

__version__ = "0.1.0"
