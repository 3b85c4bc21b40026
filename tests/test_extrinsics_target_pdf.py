"""`extrinsics target`: the print-ready PDF has the layout's physical sizes, the layout TOML reads
back, the PNG says its resolution."""

from __future__ import annotations

import io

import numpy as np
import pypdf
import pytest
from PIL import Image
from pypdf.generic import ContentStream

from traj_vln_mj.extrinsics.__main__ import main
from traj_vln_mj.extrinsics.pdf import PT_PER_M, _squares, tiling
from traj_vln_mj.extrinsics.target import CalibrationTarget, compact_target, load_target

A4_LANDSCAPE = (841.89, 595.28)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("target")
    assert main(["target", "--layout", "compact", "--out", str(out)]) == 0
    return out


def _rects(page, reader) -> list[list[float]]:
    ops = ContentStream(page.get_contents(), reader).operations
    return [[float(v) for v in operands] for operands, op in ops if op == b"re"]


def test_pdf_pages_are_a4_and_tile_the_whole_mat(written):
    reader = pypdf.PdfReader(written / "mat.pdf")
    t = tiling(compact_target(), "A4", 12.0)
    assert len(reader.pages) == t.n_pages == t.cols * t.rows == 25
    for page in reader.pages:
        box = page.mediabox
        assert (float(box.width), float(box.height)) == pytest.approx(A4_LANDSCAPE, abs=0.01)
    # the tiles' printable areas together cover the mat exactly (1.2 x 0.9 m)
    assert t.cols * t.tile_m[0] >= 1.2 > (t.cols - 1) * t.tile_m[0]
    assert t.rows * t.tile_m[1] >= 0.9 > (t.rows - 1) * t.tile_m[1]


def test_pdf_markers_have_the_layouts_physical_size_and_place(written):
    target = load_target(written / "layout.toml")
    reader = pypdf.PdfReader(written / "mat.pdf")
    t = tiling(target, "A4", 12.0)
    side_pt = target.marker_size_m * PT_PER_M
    assert side_pt == pytest.approx(0.144 / 0.0254 * 72)  # 14.4 cm markers
    margin = 12.0 / 1000 * PT_PER_M
    ph = A4_LANDSCAPE[1]
    found = set()
    for i, page in enumerate(reader.pages):
        row, col = divmod(i, t.cols)
        for x, y, w, h in _rects(page, reader):
            if abs(w - side_pt) < 0.01 and abs(h - side_pt) < 0.01:
                # back to mat metres: the square's top-left corner
                a = (x - margin) / PT_PER_M + col * t.tile_m[0]
                b = (ph - margin - (y + h)) / PT_PER_M + row * t.tile_m[1]
                found.add((round(a, 4), round(b, 4)))
    expected = set()
    for corners in target.marker_corners_base().values():
        ab = target.base_to_mat(corners[:1, :2])[0] * target.res  # TL corner, metres
        expected.add((round(ab[0], 4), round(ab[1], 4)))
    assert expected <= found and len(expected) == 8


def test_pdf_text_says_sheet_robot_side_and_marker_ids(written):
    reader = pypdf.PdfReader(written / "mat.pdf")
    text = "\n".join(p.extract_text() for p in reader.pages)
    assert "ROBOT SIDE" in text and "100 mm" in text and "row 5 / 5, column 5 / 5" in text
    for mid in range(20, 28):
        assert f"id {mid}" in text
    # the robot-side text is on the near (last) row of sheets only
    assert "ROBOT SIDE" not in reader.pages[0].extract_text()


def test_vector_drawing_matches_the_mat_image_the_fit_is_built_on():
    for target in (compact_target(), CalibrationTarget(board=None)):
        black, white, _ = _squares(target)
        w, h = target.mat_size_px
        img = np.full((h, w), 255, np.uint8)
        for colour, squares in ((0, black), (255, white)):
            for a, b, s in squares:
                a0, b0 = round(a / target.res), round(b / target.res)
                n = round((a + s) / target.res) - a0
                img[b0 : b0 + n, a0 : a0 + n] = colour
        assert np.array_equal(img, target.mat_image()[:, :, 0])


def test_layout_toml_round_trips_and_png_carries_its_dpi(written):
    assert load_target(written / "layout.toml") == compact_target()
    png = Image.open(io.BytesIO((written / "mat.png").read_bytes()))
    assert png.size == compact_target().mat_size_px
    assert png.info["dpi"] == pytest.approx((12.7, 12.7), abs=0.01)  # 2 mm per pixel


def test_bad_margin_is_refused_and_nothing_written(tmp_path, capsys):
    assert main(["target", "--margin-mm", "80", "--out", str(tmp_path / "t")]) == 2
    assert "--margin-mm" in capsys.readouterr().err and not (tmp_path / "t").exists()
