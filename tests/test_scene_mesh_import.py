"""Mesh import: every format, y-up conversion, node transforms, textures, errors, chunking."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh
from _scene_fixtures import quadrant_texture, room_mesh, textured, write_glb, write_obj, write_ply

from traj_vln_mj.errors import SceneError
from traj_vln_mj.scene.errors import (
    EmptyMeshError,
    NonFiniteMeshError,
    SceneFileNotFoundError,
    UnsupportedFormatError,
)
from traj_vln_mj.scene.mesh_import import ImportOptions, bake_palette, import_mesh, up_rotation
from traj_vln_mj.scene.spec_build import build_world_spec

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture()
def cache(tmp_path):
    return tmp_path / "cache"


def test_up_rotation_maps_up_axis_to_z():
    for axis, vec in (("y", [0, 1, 0]), ("x", [1, 0, 0]), ("z", [0, 0, 1]), ("-y", [0, -1, 0])):
        r = up_rotation(axis)
        np.testing.assert_allclose(r @ vec, [0, 0, 1], atol=1e-12)
        assert np.isclose(np.linalg.det(r), 1.0)
    np.testing.assert_allclose(up_rotation("y") @ [1, 2, 3], [1, -3, 2])  # (x,y,z)->(x,-z,y)


def test_glb_node_transform_and_yup_conversion(tmp_path, cache):
    mesh = textured(room_mesh(), quadrant_texture())
    glb = write_glb(tmp_path / "room.glb", mesh, node_offset=(10.0, -5.0, 0.0))
    imp = import_mesh(glb, cache_dir=cache)
    lo, hi = imp.bounds()
    np.testing.assert_allclose(lo, [10, -5, 0], atol=1e-5)  # node offset honoured, z up again
    np.testing.assert_allclose(hi, [14, -1, 2.5], atol=1e-5)
    assert imp.floor_z == pytest.approx(0.0, abs=1e-6)
    assert imp.n_faces == len(mesh.faces)
    part = imp.parts[0]
    assert part.texture is not None and part.texture.shape == (64, 64, 3)
    assert part.texcoords is not None and part.texcoords.shape == (len(part.vertices), 2)


def test_glb_texture_orientation_renders(tmp_path, cache):
    """UV (trimesh bottom-left origin) -> MuJoCo: the top of the image lies at +y."""
    import mujoco

    floor = trimesh.Trimesh([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0]], [[0, 1, 2], [0, 2, 3]])
    glb = write_glb(tmp_path / "floor.glb", textured(floor, quadrant_texture()))
    imp = import_mesh(glb, cache_dir=cache)
    spec = build_world_spec(imp.parts, 0.0, True)
    spec.worldbody.add_camera(name="top", pos=[2, 2, 3], xyaxes=[1, 0, 0, 0, 1, 0], fovy=90)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, 120, 160) as r:
        r.update_scene(data, "top")
        img = r.render().astype(int)
    top_left, top_right, bottom = img[40, 60], img[40, 100], img[90, 80]
    assert top_left[0] > top_left[1] + 50 and top_left[0] > top_left[2] + 50  # red
    assert top_right[1] > top_right[0] + 50  # green
    assert bottom[2] > bottom[0] + 50  # blue


def test_obj_mtl_png(tmp_path, cache):
    mesh = textured(room_mesh(), quadrant_texture())
    obj = write_obj(tmp_path / "obj", mesh)
    imp = import_mesh(obj, cache_dir=cache)
    np.testing.assert_allclose(imp.bounds(), [[0, 0, 0], [4, 4, 2.5]], atol=1e-5)  # z-up default
    assert any(p.texture is not None for p in imp.parts)
    # the MTL/PNG are part of the cache key: changing the texture re-imports
    png = next((tmp_path / "obj").glob("*.png"))
    from PIL import Image

    Image.fromarray(255 - quadrant_texture()).save(png)
    imp2 = import_mesh(obj, cache_dir=cache)
    assert imp2.key != imp.key and not imp2.from_cache


def test_ply_vertex_colours_baked_to_palette(tmp_path, cache):
    mesh = room_mesh(wall=False, box=False)
    colors = np.array(
        [[255, 0, 0, 255], [0, 255, 0, 255], [0, 0, 255, 255], [255, 255, 0, 255]], np.uint8
    )
    ply = write_ply(tmp_path / "scan.ply", mesh, colors)
    imp = import_mesh(ply, cache_dir=cache)
    part = imp.parts[0]
    assert part.texture is not None and part.texcoords is not None
    # each face samples the texel block of its mean vertex colour
    uv = part.texcoords[part.faces[:, 0]]
    h, w = part.texture.shape[:2]
    texel = part.texture[(uv[:, 1] * h).astype(int), (uv[:, 0] * w).astype(int)].astype(int)
    expected = colors[mesh.faces, :3].mean(1)
    assert np.all(np.abs(texel - expected) <= 17)


def test_bake_palette_quantises_and_blocks():
    rgb = np.array([[0, 0, 0], [255, 255, 255], [250, 250, 250], [17, 34, 51]], np.uint8)
    tex, uv = bake_palette(rgb)
    assert tex.shape[0] % 4 == 0 and tex.shape[1] % 4 == 0 and tex.shape[1] <= 256
    h, w = tex.shape[:2]
    got = tex[(uv[:, 1] * h).astype(int), (uv[:, 0] * w).astype(int)]
    np.testing.assert_array_equal(got[1], got[2])  # same 4-bit bin
    assert np.all(np.abs(got.astype(int) - rgb.astype(int)) <= 15)


def test_stl_scale_origin_and_up_override(tmp_path, cache):
    stl = tmp_path / "room.stl"
    stl.write_bytes(room_mesh().export(file_type="stl"))
    imp = import_mesh(stl, ImportOptions(scale=0.5, origin=(1.0, 2.0, 0.0)), cache_dir=cache)
    np.testing.assert_allclose(imp.bounds(), [[1, 2, 0], [3, 4, 1.25]], atol=1e-5)
    imp_y = import_mesh(stl, ImportOptions(up_axis="y"), cache_dir=cache)
    np.testing.assert_allclose(imp_y.bounds(), [[0, -2.5, 0], [4, 0, 4]], atol=1e-5)


def test_floor_to_zero_shifts_scan(tmp_path, cache):
    m = room_mesh()
    m.apply_translation((0, 0, -1.3))
    ply = write_ply(tmp_path / "low.ply", m, np.full((len(m.vertices), 4), 200, np.uint8))
    imp = import_mesh(ply, ImportOptions(floor_to_zero=True), cache_dir=cache)
    assert imp.floor_z == 0.0
    assert imp.bounds()[0, 2] == pytest.approx(0.0, abs=1e-5)
    raw = import_mesh(ply, ImportOptions(floor_to_zero=False), cache_dir=cache)
    assert raw.floor_z == pytest.approx(-1.3, abs=1e-5)


@pytest.mark.filterwarnings("ignore:.*implausible")  # a sphere is no room
def test_chunking_respects_limit(tmp_path, cache):
    sphere = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    stl = tmp_path / "s.stl"
    stl.write_bytes(sphere.export(file_type="stl"))
    # a sphere has no up (an STL of it with up_axis auto is refused as ambiguous): name one
    imp = import_mesh(stl, ImportOptions(up_axis="z", chunk_faces=1000), cache_dir=cache)
    assert len(imp.parts) == 6 and max(len(p.faces) for p in imp.parts) <= 1000
    assert imp.n_faces == 5120


def test_errors_missing_unsupported_empty_nonfinite(tmp_path, cache):
    with pytest.raises(SceneFileNotFoundError, match="not found"):
        import_mesh(tmp_path / "nope.glb", cache_dir=cache)
    bad = tmp_path / "room.fbx"
    bad.write_text("x")
    with pytest.raises(UnsupportedFormatError, match=r"\.glb.*\.ply"):
        import_mesh(bad, cache_dir=cache)
    cloud = tmp_path / "cloud.ply"
    cloud.write_bytes(trimesh.PointCloud(np.random.rand(20, 3)).export(file_type="ply"))
    with pytest.raises(EmptyMeshError, match="no triangles"):
        import_mesh(cloud, cache_dir=cache)
    m = room_mesh()
    v = np.asarray(m.vertices).copy()
    v[3, 1] = np.nan
    obj = tmp_path / "nan.obj"
    obj.write_text(
        "".join(f"v {a} {b} {c}\n" for a, b, c in v)
        + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in m.faces)
    )
    with pytest.raises(NonFiniteMeshError, match="NaN"):
        import_mesh(obj, cache_dir=cache)
    assert issubclass(NonFiniteMeshError, SceneError)
    assert not list((cache / "mesh").glob("*")) if (cache / "mesh").exists() else True


def test_obj_texture_pointing_nowhere_warns_naming_the_file(tmp_path, cache):
    from traj_vln_mj.scene.mesh_import import SceneWarning

    obj = write_obj(tmp_path / "obj", textured(room_mesh(), quadrant_texture()))
    mtl = tmp_path / "obj" / "room.mtl"
    png = next((tmp_path / "obj").glob("*.png"))
    mtl.write_text(mtl.read_text().replace(png.name, "textures/missing_wood.png"))
    with pytest.warns(SceneWarning, match=r"texture textures/missing_wood\.png .* not found"):
        imp = import_mesh(obj, ImportOptions(up_axis="z"), cache_dir=cache)
    assert any("missing_wood.png" in w for w in imp.placement.warnings)
    # a texture file that exists but is not an image: unreadable, named
    mtl.write_text(mtl.read_text().replace("textures/missing_wood.png", "broken.png"))
    (tmp_path / "obj" / "broken.png").write_bytes(b"not a png at all")
    with pytest.warns(SceneWarning, match=r"texture broken\.png .* unreadable"):
        import_mesh(obj, ImportOptions(up_axis="z"), cache_dir=cache)


def test_glb_embedded_image_unreadable_warns(tmp_path, cache):
    from traj_vln_mj.scene.mesh_import import SceneWarning, texture_problems

    glb = write_glb(tmp_path / "r.glb", textured(room_mesh(), quadrant_texture()))
    assert texture_problems(glb) == []
    raw = bytearray(glb.read_bytes())
    start = raw.find(b"\x89PNG")
    assert start > 0
    raw[start : start + 64] = b"\0" * 64  # corrupt the embedded PNG's header in place
    glb.write_bytes(bytes(raw))
    problems = texture_problems(glb)
    assert len(problems) == 1 and "embedded" in problems[0] and "unreadable" in problems[0]
    with pytest.warns(SceneWarning, match="embedded"):
        import_mesh(glb, cache_dir=cache)
