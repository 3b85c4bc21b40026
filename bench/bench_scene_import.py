"""Benchmark: import a generated 1M-triangle textured GLB cold and cached, and render RGB-D.

Prints ``name: value`` lines. Run: ``MUJOCO_GL=egl python bench/bench_scene_import.py``.
Uses a fresh temporary cache directory, so "cold" really is cold.
"""

from __future__ import annotations

import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from PIL import Image  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from traj_vln_mj.scene import load_scene  # noqa: E402
from traj_vln_mj.scene.mesh_import import import_mesh  # noqa: E402
from traj_vln_mj.scene.textures import make_texture  # noqa: E402

YUP_T_ZUP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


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


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_scene_"))
    cache = tmp / "cache"
    glb = tmp / "big.glb"
    t0 = time.perf_counter()
    n_tri = make_glb(glb)
    print(f"triangles: {n_tri}")
    print(f"glb_mb: {glb.stat().st_size / 1e6:.1f}")
    print(f"generate_s: {time.perf_counter() - t0:.2f}")

    tracemalloc.start()
    t0 = time.perf_counter()
    cold = import_mesh(glb, cache_dir=cache)
    t_cold = time.perf_counter() - t0
    _, peak_cold = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    warm = import_mesh(glb, cache_dir=cache)
    t_warm = time.perf_counter() - t0
    _, peak_warm = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert not cold.from_cache and warm.from_cache
    print(f"import_cold_s: {t_cold:.3f}")
    print(f"import_cached_s: {t_warm:.3f}")
    print(f"cached_over_cold: {t_warm / t_cold:.3f}")
    print(f"peak_python_mem_cold_mb: {peak_cold / 1e6:.0f}")
    print(f"peak_python_mem_cached_mb: {peak_warm / 1e6:.0f}")
    print(f"mesh_parts: {len(cold.parts)}")

    t0 = time.perf_counter()
    scene = load_scene(glb, cache_dir=cache)
    print(f"load_scene_cached_s (import + walkable grid): {time.perf_counter() - t0:.3f}")
    t0 = time.perf_counter()
    spec = scene.make_spec()
    x, y, _ = scene.default_start
    spec.worldbody.add_camera(name="eye", pos=[x, y, 1.25], xyaxes=[0, -1, 0, 0.3, 0, 1], fovy=55)
    model = spec.compile()
    print(f"spec_build_compile_s: {time.perf_counter() - t0:.3f}")
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 480, 640) as r:
        r.update_scene(data, "eye")
        r.render()  # first frame uploads the meshes/textures
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            r.disable_depth_rendering()
            r.update_scene(data, "eye")
            rgb = r.render()
            r.enable_depth_rendering()
            r.update_scene(data, "eye")
            depth = r.render()
            times.append(time.perf_counter() - t0)
    print(f"render_rgbd_640x480_s: {np.median(times):.3f}")
    print(f"rgb_std: {rgb.std():.1f}")
    print(f"depth_valid_frac: {np.isfinite(depth).mean():.3f}")
    print(f"max_rss_mb: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f}")


if __name__ == "__main__":
    main()
