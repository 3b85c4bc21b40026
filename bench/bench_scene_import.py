"""Benchmark: a generated 1M-triangle textured GLB from its path to the first head RGB-D frame.

Prints ``name: value`` lines. Run: ``MUJOCO_GL=egl python bench/bench_scene_import.py``.

Every ``*_ready_s`` is measured in a FRESH Python process, from ``load_scene(path)`` to the first
head-camera RGB-D frame of the G1 standing at the scene's start (``build_world``, plant reset,
render), package imports excluded (they are ``import_s``):

- ``cold_ready_s``: an empty cache (mesh import with up-axis detection, walkable grid, compile);
- ``uncached_grid_ready_s``: the mesh import cached but the walkable grid and the compiled model
  not (what a start cost before they were cached);
- ``cached_ready_s``: everything cached (mesh parts, walkable grid, compiled model);
- ``cached_ready_over_uncached_grid``: their ratio, in the same run.

The scenes use fresh temporary cache folders, so "cold" really is cold. Targets on the 2-core CI
machine: cached <= 1.0 s, cold <= 8 s.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from PIL import Image  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from traj_vln_mj.scene.textures import make_texture  # noqa: E402

YUP_T_ZUP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import traj_vln_mj.scene, traj_vln_mj.world
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world
t_import = time.perf_counter() - t0
t0 = time.perf_counter()
scene = load_scene(sys.argv[1], cache_dir=sys.argv[2], with_episodes=False)
t_scene = time.perf_counter() - t0
world = build_world(scene)
t_world = time.perf_counter() - t0
world.plant.reset(np.asarray(scene.default_start, float))
frame = world.sensors.render(world.data, "head", depth=True)
t_ready = time.perf_counter() - t0
print(json.dumps({
    "import_s": t_import, "scene_s": t_scene, "world_s": t_world, "ready_s": t_ready,
    "rgb_std": float(frame.rgb.std()), "depth_valid": float(np.isfinite(frame.depth).mean()),
    "up_axis": scene.placement.up_axis, "confidence": scene.placement.confidence,
}))
"""


def make_glb(path: Path, n_side: int = 708) -> int:
    """A 10 x 10 m room: a bumpy floor grid (2 * (n-1)^2 triangles) + walls, textured; y-up."""
    xs = np.linspace(0.0, 10.0, n_side)
    x, y = np.meshgrid(xs, xs)
    z = 0.004 * np.sin(x * 7) * np.cos(y * 5)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    idx = np.arange(n_side * n_side).reshape(n_side, n_side)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uv = v[:, :2] / 1.6
    floor_mat = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(make_texture("wood", (150, 105, 65), size=512))
    )
    floor = trimesh.Trimesh(
        v, f, process=False, visual=trimesh.visual.TextureVisuals(uv=uv, material=floor_mat)
    )
    walls = []
    for p0, p1 in (((0, 0), (10, 0)), ((10, 0), (10, 10)), ((10, 10), (0, 10)), ((0, 10), (0, 0))):
        walls.append(
            trimesh.Trimesh([[*p0, 0], [*p1, 0], [*p1, 2.6], [*p0, 2.6]], [[0, 2, 1], [0, 3, 2]])
        )
    wall = trimesh.util.concatenate(walls)
    wall_mat = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(make_texture("wallpaper", (220, 210, 185), size=256))
    )
    wv = np.asarray(wall.vertices)
    wall.visual = trimesh.visual.TextureVisuals(
        uv=np.stack([wv[:, 0] + wv[:, 1], wv[:, 2]], 1), material=wall_mat
    )
    sc = trimesh.Scene()
    sc.add_geometry(floor, geom_name="floor", node_name="floor", transform=YUP_T_ZUP)
    sc.add_geometry(wall, geom_name="walls", node_name="walls", transform=YUP_T_ZUP)
    path.write_bytes(sc.export(file_type="glb"))
    return len(f) + len(wall.faces)


def ready(glb: Path, cache: Path) -> dict:
    """Run the scene-to-first-frame child in a fresh process; its measurements."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(glb), str(cache)],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if out.returncode != 0:
        raise SystemExit(f"child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_scene_"))
    glb = tmp / "big.glb"
    t0 = time.perf_counter()
    n_tri = make_glb(glb)
    print(f"triangles: {n_tri}")
    print(f"glb_mb: {glb.stat().st_size / 1e6:.1f}")
    print(f"generate_s: {time.perf_counter() - t0:.2f}")
    print(f"load_avg_1min: {os.getloadavg()[0]:.2f}")

    cold_cache = tmp / "cold"
    cold = ready(glb, cold_cache)
    mesh_only = tmp / "mesh_only"
    shutil.copytree(cold_cache / "mesh", mesh_only / "mesh")
    uncached_grid = ready(glb, mesh_only)
    cached = ready(glb, cold_cache)
    print(f"import_s: {cached['import_s']:.3f}")
    print(f"cold_ready_s: {cold['ready_s']:.3f}")
    print(f"cold_load_scene_s: {cold['scene_s']:.3f}")
    print(f"uncached_grid_ready_s: {uncached_grid['ready_s']:.3f}")
    print(f"uncached_grid_load_scene_s: {uncached_grid['scene_s']:.3f}")
    print(f"cached_ready_s: {cached['ready_s']:.3f}")
    print(f"cached_load_scene_s: {cached['scene_s']:.3f}")
    print(f"cached_build_world_s: {cached['world_s'] - cached['scene_s']:.3f}")
    print(f"cached_ready_over_uncached_grid: {cached['ready_s'] / uncached_grid['ready_s']:.3f}")
    print(f"up_axis: {cached['up_axis']} (confidence {cached['confidence']:.2f})")
    print(f"rgb_std: {cached['rgb_std']:.1f}")
    print(f"depth_valid_frac: {cached['depth_valid']:.3f}")
    sizes = {
        ns: sum(f.stat().st_size for f in (cold_cache / ns).rglob("*") if f.is_file())
        for ns in ("mesh", "walkable", "model")
        if (cold_cache / ns).is_dir()
    }
    for ns, size in sizes.items():
        print(f"cache_{ns}_mb: {size / 1e6:.1f}")
    print(f"load_avg_1min_after: {os.getloadavg()[0]:.2f}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
