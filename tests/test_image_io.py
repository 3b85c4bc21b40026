"""The one PNG encoder: channel order, 16-bit single-channel images, bad input named."""

import cv2
import numpy as np
import pytest

from traj_vln_mj.errors import ImageError
from traj_vln_mj.image_io import atomic_write_png, encode_png


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)


def test_rgb_and_rgba_round_trip_in_the_package_channel_order():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(_decode(encode_png(rgb))[:, :, ::-1], rgb)  # OpenCV reads BGR
    np.testing.assert_array_equal(_decode(encode_png(rgb, rgb=False)), rgb)  # given as BGR
    rgba = rng.integers(0, 256, (4, 3, 4), dtype=np.uint8)
    np.testing.assert_array_equal(_decode(encode_png(rgba))[:, :, [2, 1, 0, 3]], rgba)


def test_single_channel_16_bit_is_kept_exactly_and_compression_only_changes_size():
    depth_mm = np.arange(0, 60000, 500, dtype=np.uint16).reshape(8, 15)
    fast, small = encode_png(depth_mm, compression=0), encode_png(depth_mm, compression=9)
    for data in (fast, small):
        got = _decode(data)
        assert got.dtype == np.uint16
        np.testing.assert_array_equal(got, depth_mm)
    assert len(small) < len(fast)


@pytest.mark.parametrize(
    "image",
    [np.zeros((4, 4, 2), np.uint8), np.zeros((4, 4), np.float32), np.zeros((0, 3), np.uint8)],
)
def test_a_layout_png_cannot_hold_is_an_image_error_listing_the_valid_ones(image):
    with pytest.raises(ImageError, match=r"valid: \(H, W\), \(H, W, 3\)"):
        encode_png(image)


def test_atomic_write_png_leaves_nothing_when_the_image_is_bad(tmp_path):
    path = atomic_write_png(tmp_path / "a.png", np.full((2, 2, 3), 9, np.uint8))
    np.testing.assert_array_equal(cv2.imread(str(path)), np.full((2, 2, 3), 9, np.uint8))
    with pytest.raises(ImageError):
        atomic_write_png(tmp_path / "b.png", np.zeros((2, 2), np.float64))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]
