"""Headless OpenGL backend selection for MuJoCo's off-screen renderer.

MuJoCo reads ``MUJOCO_GL`` when ``mujoco`` is first imported (with it unset, MuJoCo binds GLFW,
which needs a display). The choice is made when the project builds its first off-screen renderer
(:func:`require_backend`, called by :class:`traj_vln_mj.sensors.RgbdSensors`), never at import:
importing the package sets no environment variable and loads no GL library. A mujoco imported
earlier is re-bound to the chosen backend. The order of preference:

1. a ``MUJOCO_GL`` the user set is respected;
2. otherwise EGL (Mesa llvmpipe on CPU machines, the NVIDIA driver on GPU machines), if libEGL
   loads and a display initialises;
3. otherwise OSMesa, if libOSMesa loads.

If neither works :func:`require_backend` raises :class:`RenderBackendError` naming both and how to
install them. ``PYOPENGL_PLATFORM`` is set to match, as MuJoCo's own backends expect. Code that
builds its own ``mujoco.Renderer`` calls :func:`require_backend` first.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib
import os
import sys

from traj_vln_mj.errors import RenderBackendError

BACKENDS = ("egl", "osmesa")
_INSTALL_HINT = (
    "install Mesa's EGL (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri) or OSMesa "
    "(apt-get install libosmesa6), or set MUJOCO_GL to a backend that works here"
)


_EGL_PLATFORM_DEVICE_EXT = 0x313F


def _egl_works() -> bool:
    """True if libEGL loads and its first device display initialises (as MuJoCo's EGL backend)."""
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
    except OSError:
        return False
    lib.eglGetProcAddress.restype = ctypes.c_void_p
    lib.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    query_ptr = lib.eglGetProcAddress(b"eglQueryDevicesEXT")
    display_ptr = lib.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    if not query_ptr or not display_ptr:
        return False
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(query_ptr)
    get_display = ctypes.CFUNCTYPE(
        ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
    )(display_ptr)
    devices = (ctypes.c_void_p * 8)()
    count = ctypes.c_int()
    if not query_devices(8, devices, ctypes.byref(count)) or count.value < 1:
        return False
    display = get_display(_EGL_PLATFORM_DEVICE_EXT, devices[0], None)
    if not display:
        return False
    lib.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    lib.eglTerminate.argtypes = [ctypes.c_void_p]
    major, minor = ctypes.c_int(), ctypes.c_int()
    ok = bool(lib.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)))
    if ok:
        lib.eglTerminate(display)
    return ok


def _osmesa_works() -> bool:
    try:
        ctypes.CDLL(ctypes.util.find_library("OSMesa") or "libOSMesa.so")
    except OSError:
        return False
    return True


_PROBES = {"egl": _egl_works, "osmesa": _osmesa_works}


def select_backend() -> str | None:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if unset; return the backend or None.

    If mujoco was imported before this package with ``MUJOCO_GL`` unset (so it chose GLFW, which
    needs a display), its context class is re-bound to the chosen headless backend.
    """
    chosen = os.environ.get("MUJOCO_GL")
    if not chosen:
        chosen = next((name for name in BACKENDS if _PROBES[name]()), None)
        if chosen is None:
            return None
        os.environ["MUJOCO_GL"] = chosen
        _rebind_imported_mujoco(chosen)
    if chosen in BACKENDS:
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    return chosen


def _rebind_imported_mujoco(backend: str) -> None:
    gl_context = sys.modules.get("mujoco.rendering.classic.gl_context")
    if gl_context is None or getattr(gl_context, "_MUJOCO_GL", "") not in ("", "glfw"):
        return
    if "OpenGL" in sys.modules and os.environ.get("PYOPENGL_PLATFORM", backend) != backend:
        return  # PyOpenGL is bound to another platform already; require_backend will report it
    os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    module = importlib.import_module(f"mujoco.{backend}")
    # module attributes mujoco sets at its import (not declared by its stubs): set by namespace
    vars(gl_context).update(GLContext=module.GLContext, _MUJOCO_GL=backend)
    mujoco = sys.modules.get("mujoco")
    if mujoco is not None and hasattr(mujoco, "GLContext"):
        vars(mujoco)["GLContext"] = module.GLContext


def require_backend() -> str:
    """The backend in use; raises :class:`RenderBackendError` if no headless backend works."""
    chosen = os.environ.get("MUJOCO_GL") or select_backend()
    if not chosen:
        raise RenderBackendError(
            f"no headless OpenGL backend works: tried {BACKENDS}; {_INSTALL_HINT}"
        )
    return chosen


def check_context() -> None:
    """Create and release a 1x1 MuJoCo GL context; raises :class:`RenderBackendError` on failure."""
    backend = require_backend()
    import mujoco

    try:
        ctx = mujoco.GLContext(1, 1)
        ctx.make_current()
        ctx.free()
    except Exception as exc:  # mujoco raises several types for a missing driver
        raise RenderBackendError(
            f"MUJOCO_GL={backend} could not create an OpenGL context ({exc}); "
            f"valid headless backends are {BACKENDS}; {_INSTALL_HINT}"
        ) from exc
