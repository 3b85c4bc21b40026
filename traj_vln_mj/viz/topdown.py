"""The top-down map of a scene (``map.png`` of a run, a scene preview): one drawing function.

:func:`draw_topdown` draws the walkable map (world x right, y up; free floor light, floor the
robot's footprint does not fit on grey, blocked dark), the labelled objects' footprints, and, when
given, the reference path, the executed path, the start, the goal and its success circle, with a
scale bar and a legend panel on the right. Everything is optional but the grid, so a scene
preview calls it with only ``objects``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from traj_vln_mj.metrics import SUCCESS_DISTANCE

if TYPE_CHECKING:
    from traj_vln_mj.scene.walkable import WalkableGrid

#: A drawn legend entry: (kind "box" / "line" / "dot" / "ring" / "swatch", text, RGB colour).
LegendEntry = tuple[str, str, tuple[int, int, int]]

# RGB colours of the map's elements (also the legend's)
REFERENCE_RGB = (40, 90, 255)
EXECUTED_RGB = (230, 30, 30)
START_RGB = (30, 200, 30)
GOAL_RGB = (250, 190, 0)
OBJECT_RGB = (230, 120, 20)
FREE_RGB = (235, 235, 235)
FLOOR_RGB = (150, 150, 150)
BLOCKED_RGB = (40, 40, 40)
LEGEND_WIDTH = 250
_FONT_SCALE = 0.45


def nice_length(max_m: float) -> float:
    """The largest of 0.5, 1, 2, 5, 10, 20, ... m not longer than ``max_m`` (>= 0.5)."""
    best = 0.5
    for base in (1.0, 2.0, 5.0):
        for exp in range(0, 4):
            value = base * 10**exp
            if value <= max_m:
                best = max(best, value)
    return best


def draw_topdown(
    walkable: WalkableGrid,
    *,
    objects: Sequence[Any] = (),
    executed_xy: np.ndarray | None = None,
    reference_xy: np.ndarray | None = None,
    start: np.ndarray | Sequence[float] | None = None,
    goal: np.ndarray | Sequence[float] | None = None,
    success_radius: float = SUCCESS_DISTANCE,
    scale: int = 4,
    legend: bool = True,
) -> np.ndarray:
    """Top-down uint8 RGB map of ``walkable`` (a ``WalkableGrid``), ``scale`` pixels per cell.

    ``objects``: ``SemanticObject``s (footprint outlined, label at the centre). ``executed_xy``,
    ``reference_xy``: (N, 2) world xy paths (m). ``start``, ``goal``: world xy (m); the goal gets
    its ``success_radius`` circle (m). The legend lists only what is drawn.
    """
    import cv2

    base = walkable.to_image()
    img = cv2.resize(
        base, (base.shape[1] * scale, base.shape[0] * scale), interpolation=cv2.INTER_NEAREST
    )
    px_per_m = scale / walkable.resolution

    def px(xy: np.ndarray | Sequence[float]) -> np.ndarray:
        return (
            np.asarray(walkable.world_to_pixel(np.asarray(xy, float)[..., :2])) * scale + scale / 2
        ).astype(np.int32)

    font = cv2.FONT_HERSHEY_SIMPLEX
    drawn: list[LegendEntry] = []
    for obj in objects:
        half = np.asarray(obj.extent[:2], float) / 2
        c = np.asarray(obj.position[:2], float)
        a, b = px(c + [-half[0], half[1]]), px(c + [half[0], -half[1]])
        cv2.rectangle(img, tuple(int(v) for v in a), tuple(int(v) for v in b), OBJECT_RGB, 2)
    if objects:
        drawn.append(("box", "object (labelled)", OBJECT_RGB))
    if reference_xy is not None and len(reference_xy) > 1:
        cv2.polylines(img, [px(reference_xy).reshape(-1, 1, 2)], False, REFERENCE_RGB, 2, 16)
        drawn.append(("line", "reference path", REFERENCE_RGB))
    if executed_xy is not None and len(executed_xy) > 1:
        cv2.polylines(img, [px(executed_xy).reshape(-1, 1, 2)], False, EXECUTED_RGB, 2, 16)
        drawn.append(("line", "executed path", EXECUTED_RGB))
    if start is not None:
        cv2.circle(img, tuple(int(v) for v in px(start)), 6, START_RGB, -1, cv2.LINE_AA)
        drawn.append(("dot", "start", START_RGB))
    if goal is not None:
        g = tuple(int(v) for v in px(goal))
        cv2.circle(img, g, 7, GOAL_RGB, -1, cv2.LINE_AA)
        cv2.circle(img, g, int(round(success_radius * px_per_m)), GOAL_RGB, 2, cv2.LINE_AA)
        drawn.append(("dot", "goal", GOAL_RGB))
        drawn.append(("ring", f"success radius {success_radius:g} m", GOAL_RGB))
    for obj in objects:  # labels last, over the paths
        u, v = (int(c) for c in px(obj.position[:2]))
        _label(img, str(obj.label), (u, v))
    _scale_bar(img, px_per_m)
    if not legend:
        return img
    return _with_legend(img, drawn, font)


def _label(img: np.ndarray, text: str, centre: tuple[int, int]) -> None:
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, _FONT_SCALE, 1)
    x = int(np.clip(centre[0] - tw // 2, 0, max(0, img.shape[1] - tw)))
    y = int(np.clip(centre[1] + th // 2, th + 2, img.shape[0] - 2))
    cv2.rectangle(img, (x - 2, y - th - 3), (x + tw + 2, y + base), (255, 255, 255), -1)
    cv2.putText(img, text, (x, y), font, _FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)


def _scale_bar(img: np.ndarray, px_per_m: float) -> None:
    """A bar of a round length (about a quarter of the map width) at the bottom left."""
    import cv2

    length_m = nice_length(0.25 * img.shape[1] / px_per_m)
    n = int(round(length_m * px_per_m))
    x0, y0 = 12, img.shape[0] - 14
    cv2.rectangle(img, (x0 - 6, y0 - 24), (x0 + n + 6, y0 + 8), (255, 255, 255), -1)
    cv2.line(img, (x0, y0), (x0 + n, y0), (0, 0, 0), 3)
    for x in (x0, x0 + n):
        cv2.line(img, (x, y0 - 6), (x, y0 + 4), (0, 0, 0), 2)
    cv2.putText(
        img,
        f"{length_m:g} m",
        (x0 + n // 2 - 14, y0 - 9),
        cv2.FONT_HERSHEY_SIMPLEX,
        _FONT_SCALE,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )


def _with_legend(img: np.ndarray, drawn: list[LegendEntry], font: int) -> np.ndarray:
    """``img`` with a white legend panel on its right (the map padded to the panel's height)."""
    import cv2

    entries = [
        ("swatch", "walkable floor", FREE_RGB),
        ("swatch", "floor, robot does not fit", FLOOR_RGB),
        ("swatch", "blocked / outside", BLOCKED_RGB),
        *drawn,
    ]
    step = 24
    height = max(img.shape[0], 40 + step * (len(entries) + 2))
    out = np.full((height, img.shape[1] + LEGEND_WIDTH, 3), 255, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    x = img.shape[1] + 14
    cv2.putText(out, "legend", (x, 24), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    y = 24 + step
    for kind, text, color in entries:
        cy = y - 5
        if kind == "swatch":
            cv2.rectangle(out, (x, cy - 7), (x + 26, cy + 7), color, -1)
            cv2.rectangle(out, (x, cy - 7), (x + 26, cy + 7), (0, 0, 0), 1)
        elif kind == "box":
            cv2.rectangle(out, (x + 2, cy - 7), (x + 24, cy + 7), color, 2)
        elif kind == "line":
            cv2.line(out, (x, cy), (x + 26, cy), color, 3, cv2.LINE_AA)
        elif kind == "dot":
            cv2.circle(out, (x + 13, cy), 6, color, -1, cv2.LINE_AA)
        else:  # ring
            cv2.circle(out, (x + 13, cy), 8, color, 2, cv2.LINE_AA)
        cv2.putText(out, text, (x + 36, y), font, _FONT_SCALE, (0, 0, 0), 1, cv2.LINE_AA)
        y += step
    cv2.putText(
        out, "world x right, y up", (x, y + 4), font, _FONT_SCALE, (90, 90, 90), 1, cv2.LINE_AA
    )
    return out
