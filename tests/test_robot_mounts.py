"""Camera mounts file: loading, every bad field's error, rpy vs quaternion."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from traj_vln_mj.errors import ConfigError
from traj_vln_mj.geometry import Intrinsics, matrix_to_quat_wxyz, rpy_to_matrix
from traj_vln_mj.robot import DEFAULT_MOUNTS_PATH, G1, CameraMount, load_mounts, robot_spec

GOOD = """
[cameras.head]
parent = "torso_link"
xyz = [0.0576235, 0.01753, 0.42987]
rpy = [0.0, 0.8307767239493009, 0.0]
width = 640
height = 480
depth_min = 0.28
depth_max = 10.0

[cameras.head.intrinsics]
fx = 613.8
fy = 613.9
cx = 317.1
cy = 248.8

[cameras.neck]
parent = "torso_link"
xyz = [0.07, 0.0, 0.35]
rpy = [0.0, 0.0, 0.0]
width = 640
height = 480
fovy_deg = 50.0
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "mounts.toml"
    path.write_text(text)
    return path


def _neck(**fields: str) -> str:
    """A one-camera file; each keyword replaces (or, with value '', removes) a line."""
    lines = {
        "parent": 'parent = "torso_link"',
        "xyz": "xyz = [0.07, 0.0, 0.35]",
        "rpy": "rpy = [0.0, 0.0, 0.0]",
        "width": "width = 640",
        "height": "height = 480",
        "fovy_deg": "fovy_deg = 50.0",
    }
    for key, value in fields.items():
        lines[key] = value
    return "[cameras.neck]\n" + "\n".join(v for v in lines.values() if v) + "\n"


def test_default_file_loads():
    mounts = load_mounts(DEFAULT_MOUNTS_PATH)
    assert list(mounts) == ["head", "neck"]
    head, neck = mounts["head"], mounts["neck"]
    assert isinstance(head, CameraMount)
    assert head.intrinsics == Intrinsics(
        fx=613.8, fy=613.9, cx=317.1, cy=248.8, width=640, height=480
    )
    assert (head.depth_min, head.depth_max) == (0.28, 10.0)
    assert neck.parent == G1.TORSO_BODY
    np.testing.assert_allclose(
        neck.parent_T_camlink, [[1, 0, 0, 0.07], [0, 1, 0, 0], [0, 0, 1, 0.35], [0, 0, 0, 1]]
    )
    assert neck.intrinsics.fovy_deg == pytest.approx(50.0)
    assert 60.0 < neck.intrinsics.fovx_deg < 70.0
    assert neck.intrinsics.width == 640 and neck.intrinsics.height == 480
    assert not head.parent_T_camlink.flags.writeable


def test_good_text_loads(tmp_path):
    mounts = load_mounts(_write(tmp_path, GOOD), bodies=G1.BODY_NAMES)
    assert mounts["neck"].depth_min == 0.1 and mounts["neck"].depth_max == 10.0
    assert str(tmp_path) in mounts["neck"].source


def test_rpy_and_quat_give_the_same_mount(tmp_path):
    rng = np.random.default_rng(3)
    for _ in range(10):
        rpy = rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi])
        quat = matrix_to_quat_wxyz(rpy_to_matrix(rpy))
        a = load_mounts(_write(tmp_path, _neck(rpy=f"rpy = {list(map(float, rpy))}")))
        b = load_mounts(_write(tmp_path, _neck(rpy=f"quat_wxyz = {list(map(float, quat))}")))
        np.testing.assert_allclose(
            a["neck"].parent_T_camlink, b["neck"].parent_T_camlink, atol=1e-12
        )
    # a non-normalised quaternion is normalised
    c = load_mounts(_write(tmp_path, _neck(rpy="quat_wxyz = [2.0, 0.0, 0.0, 0.0]")))
    np.testing.assert_allclose(c["neck"].parent_T_camlink[:3, :3], np.eye(3))


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        (_neck(parent=""), ["cameras.neck.parent", "missing"]),
        (_neck(parent="parent = 3"), ["cameras.neck.parent", "body name"]),
        (_neck(xyz="xyz = [0.0, 0.0]"), ["cameras.neck.xyz", "3 numbers"]),
        (_neck(xyz='xyz = [0.0, 0.0, "a"]'), ["cameras.neck.xyz[2]", "finite number"]),
        (_neck(rpy="rpy = [0.0, 0.0]"), ["cameras.neck.rpy", "3 numbers"]),
        (_neck(rpy="rpy = [0.0, 0.0, 0.0, 0.0]"), ["cameras.neck.rpy", "3 numbers"]),
        (_neck(rpy="rpy = [0.0, 0.0, nan]"), ["cameras.neck.rpy[2]", "finite"]),
        (
            _neck(rpy="rpy = [0.0, 0.0, 0.0]\nquat_wxyz = [1.0, 0.0, 0.0, 0.0]"),
            ["cameras.neck", "exactly one of rpy", "both"],
        ),
        (_neck(rpy=""), ["cameras.neck", "exactly one of rpy", "neither"]),
        (_neck(rpy="quat_wxyz = [0.0, 0.0, 0.0, 0.0]"), ["cameras.neck.quat_wxyz", "non-zero"]),
        (_neck(rpy="quat_wxyz = [1.0, 0.0, 0.0]"), ["cameras.neck.quat_wxyz", "4 numbers"]),
        (_neck(width="width = 0"), ["cameras.neck.width", "positive integer"]),
        (_neck(width="width = 640.5"), ["cameras.neck.width", "positive integer"]),
        (_neck(height='height = "480"'), ["cameras.neck.height", "positive integer"]),
        (_neck(height="height = true"), ["cameras.neck.height", "positive integer"]),
        (_neck(height=""), ["cameras.neck.height", "missing"]),
        (_neck(fovy_deg=""), ["cameras.neck", "fovy_deg", "neither"]),
        (_neck(fovy_deg="fovy_deg = 190.0"), ["cameras.neck", "fovy"]),
        (
            _neck(
                fovy_deg="fovy_deg = 50.0\n[cameras.neck.intrinsics]\nfx = 1.0\nfy = 1.0\n"
                "cx = 1.0\ncy = 1.0"
            ),
            ["cameras.neck", "fovy_deg", "both"],
        ),
        (
            _neck(fovy_deg="[cameras.neck.intrinsics]\nfx = 600.0\nfy = 600.0\ncx = 320.0"),
            ["cameras.neck.intrinsics", "missing cy"],
        ),
        (
            _neck(
                fovy_deg="[cameras.neck.intrinsics]\nfx = -600.0\nfy = 600.0\ncx = 320.0\n"
                "cy = 240.0"
            ),
            ["cameras.neck", "fx, fy > 0"],
        ),
        (
            _neck(
                fovy_deg="[cameras.neck.intrinsics]\nfx = 600.0\nfy = 600.0\ncx = 320.0\n"
                "cy = 240.0\nk1 = 0.1"
            ),
            ["cameras.neck.intrinsics", "unknown key k1", "valid keys: fx, fy, cx, cy"],
        ),
        (_neck(width="width = 640\nfov = 60.0"), ["cameras.neck", "unknown key fov", "fovy_deg"]),
        (_neck(width="width = 640\ndepth_min = 2.0\ndepth_max = 1.0"), ["depth_min < depth_max"]),
        (_neck(width="width = 640\ndepth_min = 0.0"), ["depth_min < depth_max"]),
        ("[camera.neck]\nparent = 'torso_link'\n", ["unknown key camera", "valid keys: cameras"]),
        ("", ["at least one [cameras.<name>]"]),
        ("[cameras]\nneck = 3\n", ["cameras.neck", "expected a table"]),
        ('[cameras."my cam"]\nparent = "x"\n', ["letters, digits and underscores"]),
        ("[cameras.neck\n", ["not valid TOML"]),
    ],
)
def test_bad_field_names_field_and_file(tmp_path, text, fragments):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_mounts(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def test_unknown_parent_body_lists_bodies(tmp_path):
    path = _write(tmp_path, _neck(parent='parent = "head_link"'))
    with pytest.raises(ConfigError) as info:
        load_mounts(path, bodies=G1.BODY_NAMES)
    msg = str(info.value)
    assert "cameras.neck.parent" in msg and "'head_link'" in msg and str(path) in msg
    assert "torso_link" in msg and "left_ankle_roll_link" in msg
    # without a body list the file loads; the robot spec then rejects it the same way
    mounts = load_mounts(path)
    with pytest.raises(ConfigError) as info:
        robot_spec(mounts)
    msg = str(info.value)
    assert "cameras.neck.parent" in msg and str(path) in msg and "torso_link" in msg


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_mounts(tmp_path / "nope.toml")


def test_camera_mount_validates():
    k = Intrinsics.from_fovy(50.0, 64, 48)
    with pytest.raises(ConfigError, match="4x4"):
        CameraMount(name="a", parent="torso_link", parent_T_camlink=np.eye(3), intrinsics=k)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ConfigError, match="rotation"):
        CameraMount(name="a", parent="torso_link", parent_T_camlink=bad, intrinsics=k)
    with pytest.raises(ConfigError, match="depth_min"):
        CameraMount(
            name="a",
            parent="torso_link",
            parent_T_camlink=np.eye(4),
            intrinsics=k,
            depth_min=5.0,
            depth_max=1.0,
        )


def test_believed_intrinsics_are_the_believed_k_of_a_frame_sized_image():
    from dataclasses import replace

    from traj_vln_mj.robot.mounts import believed_intrinsics

    mounts = load_mounts()
    frame_k = replace(mounts["head"].intrinsics, cx=300.0)  # the rendered camera's own K
    assert believed_intrinsics(None, "head", frame_k) == frame_k  # no belief: the true K
    assert believed_intrinsics(mounts, "head", frame_k) == mounts["head"].intrinsics
    small = replace(frame_k, width=320, height=240)
    with pytest.raises(ConfigError, match=r"cameras.head: the believed image is 640x480 px but"):
        believed_intrinsics(mounts, "head", small)
    with pytest.raises(ConfigError, match="no camera 'down'"):
        believed_intrinsics(mounts, "down", frame_k)


def test_believed_mounts_are_checked_against_the_robot_like_rendered_ones(tmp_path):
    from traj_vln_mj.robot.model import check_believed_mounts

    true = load_mounts()
    path = tmp_path / "believed.toml"
    path.write_text(GOOD.replace('parent = "torso_link"', 'parent = "torso_lnk"', 1))
    typo = load_mounts(path)  # the file alone is well formed
    with pytest.raises(ConfigError) as believed_err:
        check_believed_mounts(typo, true, cameras=("head",))
    with pytest.raises(ConfigError) as rendered_err:
        robot_spec(typo)  # what --mounts gets
    assert str(believed_err.value) == str(rendered_err.value)
    assert f"{path}: cameras.head.parent: unknown body 'torso_lnk'" in str(believed_err.value)
    path.write_text(GOOD.replace("[cameras.head", "[cameras.front"))
    with pytest.raises(ConfigError, match=r"no \[cameras.head\] table"):
        check_believed_mounts(load_mounts(path), true, cameras=("head",))
    check_believed_mounts(true, true, cameras=("head", "neck"))  # the shipped file passes
