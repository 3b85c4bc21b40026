"""Up axis on scan-like rooms (issue 21): each generated scan (``_scene_scans.SCAN_LIKE``) is
written as GLB and as OBJ in all six orientations and imported with ``up_axis="auto"``; the table
below says what must happen: the true axis detected (confidently enough to overrule glTF's +y),
or, for an OBJ, a one-line refusal naming the true axis among its two suggestions. Then glTF's
0.8 rule, and the run entry point refusing an ambiguous OBJ with exit 2 before any episode."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
import trimesh
from _scene_scans import SCAN_LIKE, in_file_frame, scan_like, write_mesh

from traj_vln_mj.errors import TrajVlnError
from traj_vln_mj.outcomes import BAD_INPUT_EXIT
from traj_vln_mj.scene.errors import AmbiguousUpAxisError
from traj_vln_mj.scene.mesh_import import ImportOptions, SceneWarning, import_mesh
from traj_vln_mj.scene.up_axis import (
    AMBIGUOUS_BELOW,
    GLTF_OVERRIDE_CONFIDENCE,
    UP_AXES,
    UpAxisDetection,
    choose_up_axis,
    detect_up_axis,
)

DETECTED, REFUSED = "detected", "refused"
# What an import of each scan-like room must do (measured confidences: docs/scenes.md). main
# before issue 21 got the phone bedroom wrong in its three negative orientations (an unclear sign
# read as +: the y-down OBJ ran on y) and overrode the y-up GLB of the narrow study to -x
# (axis confidence 0.55 >= its 0.5), so those rows fail there.
EXPECTED: dict[str, str] = {
    "phone bedroom": DETECTED,
    "living room": DETECTED,
    "long hall": DETECTED,
    "narrow study": DETECTED,
    "narrow study, door shut": REFUSED,  # without the doorway its desk wall looks like a floor
    "corridor": DETECTED,
    "one-sided corridor": DETECTED,  # its things stand along one wall: that could be the floor
    "closed empty room": REFUSED,  # six alike sides, door shut
}


@functools.cache
def _world(name: str) -> trimesh.Trimesh:
    return scan_like(**SCAN_LIKE[name])


def _write(tmp_path, name: str, axis: str, suffix: str):
    return write_mesh(tmp_path / f"scan{suffix}", in_file_frame(_world(name), axis))


def test_the_table_covers_every_scan_like_room():
    assert set(EXPECTED) == set(SCAN_LIKE)


@pytest.mark.parametrize("suffix", [".glb", ".obj"])
@pytest.mark.parametrize("axis", UP_AXES)
@pytest.mark.parametrize("name", [n for n, e in EXPECTED.items() if e == DETECTED])
def test_scan_like_rooms_are_detected_in_every_orientation(tmp_path, name, axis, suffix):
    """The file's true up axis, confident enough that a GLB not written y-up is overruled too;
    the room then stands: floor at z = 0 and its height up, not sideways."""
    path = _write(tmp_path, name, axis, suffix)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SceneWarning)  # no warning: the answer is clear
        imp = import_mesh(path, ImportOptions(floor_to_zero=True), use_cache=False)
    pl = imp.placement
    assert pl.up_axis == axis and pl.source == "detected", (name, pl.describe())
    assert pl.confidence >= GLTF_OVERRIDE_CONFIDENCE, (name, pl.describe())
    height = SCAN_LIKE[name]["height"]  # and the rotation puts the walls up
    lo, hi = imp.bounds()
    assert imp.floor_z == 0.0 and lo[2] == pytest.approx(0.0, abs=0.1)
    assert hi[2] == pytest.approx(height, abs=0.1)


@pytest.mark.parametrize("axis", UP_AXES)
@pytest.mark.parametrize("name", [n for n, e in EXPECTED.items() if e == REFUSED])
def test_ambiguous_scans_are_refused_as_obj_naming_the_true_axis(tmp_path, name, axis):
    """No guess: one line, the two likeliest axes, the true one among them, how to pass it."""
    path = _write(tmp_path, name, axis, ".obj")
    with pytest.raises(AmbiguousUpAxisError) as err:
        import_mesh(path, use_cache=False)
    line = str(err.value)
    assert "\n" not in line and str(path) in line
    assert f"--up-axis={axis} " in line + " ", line
    assert line.count("--up-axis=") == 2


@pytest.mark.parametrize("name", [n for n, e in EXPECTED.items() if e == REFUSED])
def test_ambiguous_scans_written_y_up_as_glb_keep_gltf_y(tmp_path, name):
    """glTF says y-up and the geometry does not overrule it: y stands (a GLB of such a room
    that breaks glTF's rule needs --up-axis; docs/scenes.md says so)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        imp = import_mesh(_write(tmp_path, name, "y", ".glb"), use_cache=False)
    assert imp.placement.up_axis == "y"
    assert imp.placement.confidence < GLTF_OVERRIDE_CONFIDENCE
    for w in caught:  # a geometry that leans elsewhere is named, y kept
        assert issubclass(w.category, SceneWarning) and "kept y" in str(w.message), w


def test_cases_main_got_wrong(tmp_path):
    """The y-up GLB of the narrow study keeps y; the y-down OBJ of the phone bedroom is -y."""
    study = import_mesh(_write(tmp_path, "narrow study", "y", ".glb"), use_cache=False)
    assert study.placement.up_axis == "y"
    bedroom = import_mesh(_write(tmp_path, "phone bedroom", "-y", ".obj"), use_cache=False)
    assert bedroom.placement.up_axis == "-y" and bedroom.placement.source == "detected"


def _detection(axis: str, confidence: float) -> UpAxisDetection:
    return UpAxisDetection(axis, confidence, confidence, 1.0, "y", {})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("axis", "confidence", "used"),
    [
        ("x", 0.52, "y"),  # the phone scan of issue 21: its geometry's 0.52 must not overrule
        ("z", 0.79, "y"),
        ("z", 0.80, "z"),
        ("z", 0.98, "z"),  # habitat's z-up stage
        ("-y", 0.79, "y"),
        ("-y", 0.85, "-y"),
        ("y", 0.10, "y"),
    ],
)
def test_gltf_y_stands_unless_another_axis_reaches_0_8(axis, confidence, used):
    assert choose_up_axis(_detection(axis, confidence), "y")[0] == used
    assert choose_up_axis(_detection(axis, confidence), None)[0] == axis  # OBJ: the detection


def test_refusal_threshold_is_the_ambiguity_threshold():
    assert _detection("z", AMBIGUOUS_BELOW - 1e-6).ambiguous
    assert not _detection("z", AMBIGUOUS_BELOW).ambiguous


def test_run_refuses_an_ambiguous_obj_before_the_episode(tmp_path, monkeypatch, capsys):
    """``run`` on an OBJ the geometry cannot place: exit 2, one line naming the --up-axis to
    pass, no run folder; naming the axis loads the scene."""
    from traj_vln_mj.run import main
    from traj_vln_mj.scene import load_scene

    monkeypatch.setenv("TRAJ_VLN_MJ_CACHE", str(tmp_path / "cache"))
    obj = _write(tmp_path, "closed empty room", "-y", ".obj")
    out = tmp_path / "run"
    rc = main([str(obj), "go to the door", "--no-video", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == BAD_INPUT_EXIT, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--up-axis=-y" in lines[0]
    assert "Traceback" not in err and not out.exists()
    assert issubclass(AmbiguousUpAxisError, TrajVlnError)
    scene = load_scene(obj, up_axis="-y", with_episodes=False)
    assert scene.placement.source == "given"
    np.testing.assert_allclose(scene.mesh.bounds()[:, 2], [0.0, 2.8], atol=0.05)


@pytest.mark.parametrize("variant", ["all faces flipped", "double-sided", "in centimetres"])
def test_winding_and_units_do_not_change_the_axis(variant):
    """The phone bedroom (the least certain detected room) with its winding reversed everywhere
    (an exporter's handedness flip), every face doubled the other way, or in centimetres."""
    tris = np.asarray(_world("phone bedroom").triangles)
    tris = {
        "all faces flipped": tris[:, ::-1],
        "double-sided": np.concatenate([tris, tris[:, ::-1]]),
        "in centimetres": tris * 100.0,
    }[variant]
    det = detect_up_axis(tris)
    assert det.axis == "z" and not det.ambiguous, det
