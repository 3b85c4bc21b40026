"""The print-ready calibration mat: a PDF at exact physical size, tiled over A4 or Letter sheets.

Every marker and ChArUco square is drawn as vector rectangles in PDF points (1/72 inch), so the
printed size is exact when the sheets are printed at 100 % ("actual size", no fit-to-page): each
marker is one black square of its full side with its white cells on top. The mat is cut into
tiles of the sheet's printable area (``margin_mm`` on every side); each sheet carries crop marks
at its tile's corners (trim along them and butt the sheets edge to edge), its row and column, a
100 mm scale bar to check the print, the ids of the markers on it, and an arrow to the robot's
side; the sheets of the near edge say "ROBOT SIDE". Grey alignment ticks at the middle of each
tile edge (inside it, 4 mm) meet the neighbouring sheet's ticks when the sheets are butted.
Written with ReportLab (BSD licence), imported lazily.

Mat coordinates as in :mod:`target`: ``(a, b)`` from the mat's top-left (far, left) corner,
``a`` to the right, ``b`` down towards the robot, here in metres.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import cv2
import numpy as np

from traj_vln_mj.extrinsics.target import CalibrationTarget

if TYPE_CHECKING:
    from reportlab.pdfgen.canvas import Canvas

Square = tuple[float, float, float]
"""A filled square of the mat: (a, b, side) in metres, mat edge coordinates."""
Label = tuple[int, float, float]
"""A marker label: (id, a, b) in metres, mat edge coordinates."""

#: Points per metre (1 pt = 1/72 inch).
PT_PER_M = 72.0 / 0.0254


class Paper(StrEnum):
    """Sheet sizes the PDF is tiled over."""

    A4 = "A4"
    LETTER = "Letter"
    A3 = "A3"


#: (width, height) in points, portrait.
PAPER_PT = {
    Paper.A4: (595.2756, 841.8898),
    Paper.LETTER: (612.0, 792.0),
    Paper.A3: (841.8898, 1190.5512),
}


@dataclass(frozen=True, kw_only=True)
class Tiling:
    """How the mat is cut: ``cols`` x ``rows`` sheets of ``page_pt`` (w, h) points, each
    holding ``tile_m`` (w, h) metres of the mat; ``landscape`` when the sheets are turned."""

    paper: Paper
    landscape: bool
    page_pt: tuple[float, float]
    tile_m: tuple[float, float]
    cols: int
    rows: int
    margin_m: float

    @property
    def n_pages(self) -> int:
        """Number of sheets."""
        return self.cols * self.rows


def tiling(
    target: CalibrationTarget, paper: Paper | str = Paper.A4, margin_mm: float = 12.0
) -> Tiling:
    """The tiling with the fewest sheets (portrait or landscape)."""
    paper = Paper(paper)
    w_m, h_m = (n * target.res for n in target.mat_size_px)
    margin = margin_mm / 1000.0
    options: list[Tiling] = []
    for landscape in (False, True):
        pw, ph = PAPER_PT[paper]
        if landscape:
            pw, ph = ph, pw
        tw, th = pw / PT_PER_M - 2 * margin, ph / PT_PER_M - 2 * margin
        cols, rows = math.ceil(w_m / tw - 1e-9), math.ceil(h_m / th - 1e-9)
        t = Tiling(
            paper=paper,
            landscape=landscape,
            page_pt=(pw, ph),
            tile_m=(tw, th),
            cols=cols,
            rows=rows,
            margin_m=margin,
        )
        options.append(t)
    return min(options, key=lambda t: t.n_pages)  # the first of equals: portrait


def _squares(target: CalibrationTarget) -> tuple[list[Square], list[Square], list[Label]]:
    """Black squares of the mat: (a, b, side) in metres, plus white cells: (a, b, side), and the
    marker labels (id, a, b) (text under each floor marker)."""
    res = target.res
    d = target.cv_dictionary()
    black: list[Square] = []
    white: list[Square] = []
    labels: list[Label] = []

    def marker(mid: int, a0: float, b0: float, side: float) -> None:
        bits = d.markerSize + 2
        cells = cv2.aruco.generateImageMarker(d, mid, bits)
        black.append((a0, b0, side))
        cell = side / bits
        for r, c in zip(*np.nonzero(cells > 127), strict=True):
            white.append((a0 + c * cell, b0 + r * cell, cell))

    n = target.marker_px
    for m in target.markers:
        ab = target.base_to_mat([[m.x, m.y]])[0]
        a0, b0 = round(ab[0] - n / 2), round(ab[1] - n / 2)
        marker(m.id, a0 * res, b0 * res, n * res)
        labels.append((m.id, (a0 + n / 2) * res, (b0 + n) * res))
    if target.board is not None:
        cols, rows = target.board.squares
        sq = target.board.square_px
        a0, b0 = target._board_origin_px()
        board = target.cv_board()
        ids = iter(np.asarray(board.getIds()).ravel())
        mk = target.board.marker_px
        for r in range(rows):
            for c in range(cols):
                a, b = (a0 + c * sq) * res, (b0 + r * sq) * res
                if (r + c) % 2 == 0:  # OpenCV's ChArUco: black squares at even r + c
                    black.append((a, b, sq * res))
                else:
                    off = (sq - mk) / 2 * res
                    marker(int(next(ids)), a + off, b + off, mk * res)
    return black, white, labels


def mat_pdf(
    target: CalibrationTarget, paper: Paper | str = Paper.A4, margin_mm: float = 12.0
) -> bytes:
    """PDF bytes of the mat tiled over sheets of ``paper`` (see the module docstring)."""
    from reportlab.pdfgen import canvas

    t = tiling(target, paper, margin_mm)
    black, white, labels = _squares(target)
    w_m, h_m = (n * target.res for n in target.mat_size_px)
    buf = io.BytesIO()
    c = canvas.Canvas(buf, pagesize=t.page_pt, invariant=1)
    c.setTitle("traj_vln_mj calibration mat")
    c.setAuthor("python -m traj_vln_mj.extrinsics target")
    pw, ph = t.page_pt
    m = t.margin_m * PT_PER_M
    for row in range(t.rows):
        for col in range(t.cols):
            a0, b0 = col * t.tile_m[0], row * t.tile_m[1]
            tw = min(t.tile_m[0], w_m - a0) * PT_PER_M
            th = min(t.tile_m[1], h_m - b0) * PT_PER_M

            def page_xy(a: float, b: float, a0: float = a0, b0: float = b0) -> tuple[float, float]:
                return m + (a - a0) * PT_PER_M, ph - m - (b - b0) * PT_PER_M

            _draw_tile(c, black, white, labels, page_xy, (m, ph - m - th, tw, th), t, (a0, b0))
            _draw_marks(c, (m, ph - m - th, tw, th), t, row, col, target)
            c.showPage()
    c.save()
    return buf.getvalue()


def _draw_tile(
    c: Canvas,
    black: list[Square],
    white: list[Square],
    labels: list[Label],
    page_xy: Callable[[float, float], tuple[float, float]],
    box: tuple[float, float, float, float],
    t: Tiling,
    origin: tuple[float, float],
) -> None:
    x, y, w, h = box
    c.saveState()
    p = c.beginPath()
    p.rect(x, y, w, h)
    c.clipPath(p, stroke=0, fill=0)
    a0, b0 = origin
    a1, b1 = a0 + t.tile_m[0], b0 + t.tile_m[1]

    def visible(a: float, b: float, s: float) -> bool:
        return a < a1 and a + s > a0 and b < b1 and b + s > b0

    c.setFillColorRGB(0, 0, 0)
    for a, b, s in black:
        if visible(a, b, s):
            px, py = page_xy(a, b + s)
            c.rect(px, py, s * PT_PER_M, s * PT_PER_M, stroke=0, fill=1)
    c.setFillColorRGB(1, 1, 1)
    for a, b, s in white:
        if visible(a, b, s):
            px, py = page_xy(a, b + s)
            c.rect(px, py, s * PT_PER_M, s * PT_PER_M, stroke=0, fill=1)
    c.setFillColorRGB(0.35, 0.35, 0.35)
    c.setFont("Helvetica", 9)
    for mid, a, b in labels:
        if a0 <= a <= a1 and b0 <= b + 0.004 <= b1:
            px, py = page_xy(a, b + 0.004)
            c.drawCentredString(px, py - 9, f"id {mid}")
    c.restoreState()


def _draw_marks(
    c: Canvas,
    box: tuple[float, float, float, float],
    t: Tiling,
    row: int,
    col: int,
    target: CalibrationTarget,
) -> None:
    x, y, w, h = box
    pw, ph = t.page_pt
    c.setStrokeColorRGB(0, 0, 0)
    c.setLineWidth(0.4)
    gap, length = 2 * PT_PER_M / 1000, 8 * PT_PER_M / 1000
    for cx, cy, sx, sy in (
        (x, y, -1, -1),
        (x + w, y, 1, -1),
        (x, y + h, -1, 1),
        (x + w, y + h, 1, 1),
    ):
        c.line(cx + sx * gap, cy, cx + sx * (gap + length), cy)  # crop marks, outside the tile
        c.line(cx, cy + sy * gap, cx, cy + sy * (gap + length))
    # alignment ticks inside the tile at each edge's midpoint: they meet the neighbour's
    c.setStrokeColorRGB(0.5, 0.5, 0.5)
    tick = 4 * PT_PER_M / 1000
    c.line(x + w / 2, y, x + w / 2, y + tick)
    c.line(x + w / 2, y + h, x + w / 2, y + h - tick)
    c.line(x, y + h / 2, x + tick, y + h / 2)
    c.line(x + w, y + h / 2, x + w - tick, y + h / 2)
    c.setFillColorRGB(0, 0, 0)
    c.setFont("Helvetica", 8)
    top = ph - 0.6 * t.margin_m * PT_PER_M
    c.drawString(
        x,
        top,
        f"sheet row {row + 1} / {t.rows}, column {col + 1} / {t.cols} ({t.paper.value}"
        f"{' landscape' if t.landscape else ''}); print at 100 % (actual size); trim at the "
        "crop marks, butt the sheets edge to edge",
    )
    # 100 mm scale bar in the bottom margin
    bar = 100 * PT_PER_M / 1000
    by = 0.35 * t.margin_m * PT_PER_M
    c.setLineWidth(1.0)
    c.line(x, by, x + bar, by)
    c.line(x, by - 3, x, by + 3)
    c.line(x + bar, by - 3, x + bar, by + 3)
    c.drawString(x + bar + 6, by - 3, "100 mm: check this bar")
    # the robot stands beyond the mat's near (bottom) edge
    ax = x + w - 40
    c.line(ax, by + 10, ax, by - 2)
    c.line(ax - 4, by + 2, ax, by - 2)
    c.line(ax + 4, by + 2, ax, by - 2)
    c.drawRightString(ax - 8, by - 3, "robot this way")
    if row == t.rows - 1:
        c.setFont("Helvetica-Bold", 14)
        c.drawCentredString(
            x + w / 2, y + 14, f"ROBOT SIDE (near edge {target.near_x:.2f} m ahead of the pelvis)"
        )
        c.setLineWidth(2.0)
        mx = x + w / 2
        c.line(mx, y + 60, mx, y + 34)
        c.line(mx - 8, y + 44, mx, y + 34)
        c.line(mx + 8, y + 44, mx, y + 34)


def png_with_dpi(image: np.ndarray, metres_per_px: float) -> bytes:
    """PNG bytes of an (H, W, 3) RGB uint8 image whose pHYs chunk says its physical resolution
    (pixels per metre; read as DPI by image viewers and print dialogs)."""
    from PIL import Image

    dpi = 0.0254 / metres_per_px
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG", dpi=(dpi, dpi))
    return buf.getvalue()
