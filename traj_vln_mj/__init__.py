"""traj_vln_mj: a MuJoCo testbed for Traj-VLN planners on a Unitree G1.

Importing the package (or any of its modules) has no side effects: no environment variable is
set and no GL library is loaded. The headless OpenGL backend (EGL, then OSMesa) is chosen when the
first off-screen renderer is built; see :mod:`traj_vln_mj.gl`.
"""

__version__ = "0.1.0"
