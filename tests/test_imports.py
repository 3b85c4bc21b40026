"""Importing any module of the package has no side effects: no environment variable changes and
no GL library is loaded; the headless backend is chosen at the first renderer."""

from __future__ import annotations

import json
import os
import subprocess
import sys

PROBE = r"""
import importlib, json, os, pkgutil, sys
import cv2  # noqa: F401  (cv2's own __init__ sets LD_LIBRARY_PATH: third-party, not ours)
import mujoco  # noqa: F401  (with MUJOCO_GL unset mujoco loads no GL library at import)
before = dict(os.environ)
import traj_vln_mj
failed = []
for info in pkgutil.walk_packages(traj_vln_mj.__path__, "traj_vln_mj."):
    if info.name.rsplit(".", 1)[-1] == "__main__":
        continue
    try:
        importlib.import_module(info.name)
    except ImportError as exc:  # an optional extra that is not installed
        failed.append(f"{info.name}: {exc}")
changed = {k: os.environ.get(k) for k in set(before) | set(os.environ)
           if before.get(k) != os.environ.get(k)}
maps = open("/proc/self/maps").read()
gl_libs = sorted({ln.split()[-1] for ln in maps.splitlines() if "libEGL" in ln or "OSMesa" in ln})
modules = sorted(m for m in sys.modules if m.startswith("traj_vln_mj"))
print(json.dumps({"changed": changed, "gl": gl_libs, "failed": failed, "modules": len(modules)}))
"""


def test_importing_every_module_sets_nothing_and_loads_no_gl():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["changed"] == {}, report["changed"]
    assert report["gl"] == [], report["gl"]
    assert report["failed"] == [] and report["modules"] > 80, report
