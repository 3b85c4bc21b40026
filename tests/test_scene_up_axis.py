"""Up-axis detection from the geometry: six orientations, furnished or bare, two storeys, glTF's
y-up default, ambiguity warnings, implausible scale, and the run CLI's accepted values."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _scene_fixtures import room_mesh, write_glb
from _scene_scans import (
    in_file_frame,
    scan_room,
    slab_with_table_and_box,
    two_storey,
    write_mesh,
)

from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.scene.errors import AmbiguousUpAxisError
from traj_vln_mj.scene.mesh_import import ImportOptions, SceneWarning, import_mesh
from traj_vln_mj.scene.up_axis import AMBIGUOUS_BELOW, UP_AXES, check_scale, detect_up_axis

SCENES = {
    "furnished room": lambda: scan_room(furnished=True),
    "bare room": lambda: scan_room(furnished=False),
    "furnished room with ceiling": lambda: scan_room(furnished=True, ceiling=True),
    "two storeys": lambda: two_storey(furnished=True),
    "slab, table and box": slab_with_table_and_box,
}


@pytest.mark.parametrize("name", list(SCENES))
@pytest.mark.parametrize("axis", UP_AXES)
def test_detects_each_orientation(name, axis):
    tris = np.asarray(in_file_frame(SCENES[name](), axis).triangles)
    det = detect_up_axis(tris)
    assert det.axis == axis, (name, det)
    assert det.confidence >= AMBIGUOUS_BELOW and not det.ambiguous
    assert det.scores[axis] == max(det.scores.values())
    assert det.scores[axis] == pytest.approx(
        -det.scores[axis.lstrip("-") if "-" in axis else "-" + axis]
    )


def test_symmetric_empty_box_is_ambiguous_and_import_refuses_naming_both_axes(tmp_path):
    """A closed empty box (floor and ceiling alike) has no sign cue: an OBJ/PLY/STL of it is
    refused in one line naming both signs of the axis, not run on a guess; naming it works."""
    tris = np.asarray(scan_room(furnished=False, ceiling=True).triangles)
    assert detect_up_axis(tris).ambiguous
    ply = write_mesh(tmp_path / "box.ply", scan_room(furnished=False, ceiling=True))
    with pytest.raises(AmbiguousUpAxisError, match=r"--up-axis=z or --up-axis=-z") as err:
        import_mesh(ply, cache_dir=tmp_path / "c")
    assert "\n" not in str(err.value) and isinstance(err.value, TrajVlnError)
    assert not list((tmp_path / "c").glob("mesh/*/manifest.json"))  # nothing cached
    imp = import_mesh(ply, ImportOptions(up_axis="z"), cache_dir=tmp_path / "c")
    assert imp.placement.source == "given" and imp.placement.up_axis == "z"


@pytest.mark.parametrize(("axis", "suffix"), [("-y", ".obj"), ("x", ".ply"), ("-z", ".stl")])
def test_import_places_rotated_scans_upright(tmp_path, axis, suffix):
    """A y-down reconstruction (and others) lands z-up with its floor at 0, untouched xy size."""
    world = scan_room(furnished=True)
    path = write_mesh(tmp_path / f"scan{suffix}", in_file_frame(world, axis))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)  # no warning for a clear scan
        imp = import_mesh(path, ImportOptions(floor_to_zero=True), cache_dir=tmp_path / "c")
    assert imp.placement.up_axis == axis and imp.placement.source == "detected"
    lo, hi = imp.bounds()
    np.testing.assert_allclose(hi - lo, np.ptp(world.vertices, axis=0), atol=1e-4)
    assert imp.floor_z == 0.0 and lo[2] == pytest.approx(-0.0, abs=1e-4)
    assert hi[2] == pytest.approx(2.6, abs=1e-4)  # walls up, not sideways
    again = import_mesh(path, ImportOptions(floor_to_zero=True), cache_dir=tmp_path / "c")
    assert again.from_cache and again.placement == imp.placement


def test_gltf_keeps_y_unless_the_geometry_is_confident(tmp_path):
    # a proper y-up GLB (z-up room under a y-up node transform): y, no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)
        yup = import_mesh(write_glb(tmp_path / "y.glb", room_mesh()), cache_dir=tmp_path / "c")
    assert yup.placement.up_axis == "y"
    # a z-up stage GLB (habitat style, no conversion node): the floor is clearly z -> z
    zglb = write_mesh(tmp_path / "z.glb", slab_with_table_and_box())
    zup = import_mesh(zglb, cache_dir=tmp_path / "c")
    assert zup.placement.up_axis == "z" and zup.placement.source == "detected"
    assert zup.placement.detection.axis_confidence >= 0.5
    np.testing.assert_allclose(zup.bounds()[1, 2], 2.0, atol=1e-4)
    # an ambiguous z-up GLB: the file's y-up stands, with a warning naming the override
    amb = write_mesh(tmp_path / "amb.glb", scan_room(furnished=False, ceiling=True))
    with pytest.warns(SceneWarning, match=r"glTF is y-up.*--up-axis=z"):
        kept = import_mesh(amb, cache_dir=tmp_path / "c")
    assert kept.placement.up_axis == "y" and kept.placement.source == "format"


def test_given_axis_is_used_as_is(tmp_path):
    path = write_mesh(tmp_path / "r.ply", in_file_frame(scan_room(), "x"))
    imp = import_mesh(path, ImportOptions(up_axis="z"), cache_dir=tmp_path / "c")
    assert imp.placement.source == "given" and imp.placement.detection is None
    assert imp.placement.up_axis == "z"


@pytest.mark.parametrize(("file_scale", "factor"), [(100.0, 0.01), (0.006, 100.0)])
def test_implausible_scale_is_flagged_with_the_factor(tmp_path, file_scale, factor):
    """A room written in centimetres (floor 500 'm') or shrunk to 3 cm: the warning names the
    scale that brings the floor to room size."""
    mesh = scan_room()
    mesh.vertices = np.asarray(mesh.vertices) * file_scale
    path = write_mesh(tmp_path / "r.ply", mesh)
    with pytest.warns(SceneWarning, match=rf"implausible.*use scale {factor:g}"):
        imp = import_mesh(path, cache_dir=tmp_path / "c")
    assert imp.placement.suggested_scale == pytest.approx(factor)
    fixed = import_mesh(path, ImportOptions(scale=factor), cache_dir=tmp_path / "c")
    assert fixed.placement.suggested_scale is None
    assert 2.5 < fixed.placement.floor_across_m < 6.0  # 5 m or 3 m, room-sized


def test_check_scale_maths():
    xy = np.array([[0, 0], [4, 0], [4, 3], [0, 3]], float)
    assert check_scale(xy).plausible and check_scale(xy).floor_across_m == pytest.approx(4.0)
    assert check_scale(xy * 100).suggested_scale == pytest.approx(0.01)
    assert check_scale(xy * 0.01).suggested_scale == pytest.approx(100.0)


def test_run_cli_accepts_every_up_axis():
    from traj_vln_mj.run import parse_args

    for value in ("auto", "x", "-x", "y", "-y", "z", "-z"):
        assert parse_args(["room.glb", "go", f"--up-axis={value}"]).up_axis == value
    assert parse_args(["room.glb", "go"]).up_axis is None


@pytest.mark.parametrize("axis", UP_AXES)
def test_scan_noise_and_flipped_faces_do_not_change_the_answer(axis):
    """1 cm vertex noise on a subdivided furnished room and 30 % of faces wound the other way
    (scans' normals are not consistent): the same axis, still confident."""
    import trimesh

    rng = np.random.default_rng(1)
    m = scan_room(furnished=True).subdivide().subdivide()
    v = np.asarray(m.vertices) + rng.normal(0.0, 0.01, (len(m.vertices), 3))
    f = np.asarray(m.faces).copy()
    flip = rng.random(len(f)) < 0.3
    f[flip] = f[flip][:, ::-1]
    noisy = trimesh.Trimesh(v, f, process=False)
    det = detect_up_axis(np.asarray(in_file_frame(noisy, axis).triangles))
    assert det.axis == axis and det.confidence >= 0.5
