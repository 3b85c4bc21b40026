"""The caption strip under each video frame, and the down panel's placeholder.

One drawing function (:func:`draw_caption`) renders what a frame says: the planner call it belongs
to, the simulated time, the planner's raw answer and what was executed. Text is drawn with
OpenCV's Hershey font, which has ASCII only, so the answer's arrows are spelled out
(:func:`ascii_answer`: ``←`` -> ``<``, ``→`` -> ``>``, ``↓`` -> ``DOWN``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

#: Height of the caption strip in pixels (480 + 96 = 576 keeps H.264's 16-pixel blocks).
CAPTION_HEIGHT = 96
_FONT_SCALE = 0.55
_LINE_STEP = 28
_MARGIN = 10
_ARROWS = {"←": "<", "→": ">", "↓": "DOWN", "↑": "^"}
PLACEHOLDER_TEXT = "no down-looking view yet"


class Caption(NamedTuple):
    """The three lines of one frame's caption."""

    header: str
    answer: str
    executed: str


def ascii_answer(text: str | None) -> str:
    """``text`` on one ASCII line: arrows spelled out, whitespace collapsed, other symbols ``?``."""
    if not text:
        return ""
    out = "".join(_ARROWS.get(ch, ch) for ch in text)
    out = " ".join(out.split())
    return out.encode("ascii", "replace").decode("ascii")


def caption_for(record: Any, time_s: float | None) -> Caption:
    """The caption of a frame belonging to planner call ``record`` (an episode ``CallRecord``).

    ``record`` None (a frame before any call finished) gives an empty answer; ``time_s`` is the
    frame's simulated time in seconds.
    """
    when = "" if time_s is None else f"   t = {time_s:6.1f} s (sim)"
    if record is None:
        return Caption(f"before the first planner call{when}", "answer: -", "executed: -")
    answer = ascii_answer(record.stage1_text) or "-"
    if record.stage2_text:
        answer += "  |  " + ascii_answer(record.stage2_text)
    executed = record.executed or "nothing"
    extra = []
    if record.collisions:
        extra.append(f"{record.collisions} collision periods")
    if record.skipped_pixels:
        extra.append(f"{record.skipped_pixels} pixels skipped (no depth)")
    if record.error:
        extra.append(f"error: {ascii_answer(record.error)}")
    if extra:
        executed += "  |  " + "; ".join(extra)
    return Caption(f"call {record.index}{when}", f"answer: {answer}", f"executed: {executed}")


def _fit(text: str, width: int) -> str:
    """``text`` cut (with ``...``) to fit ``width`` pixels at the caption font."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    if cv2.getTextSize(text, font, _FONT_SCALE, 1)[0][0] <= width:
        return text
    lo, hi = 0, len(text)
    while lo < hi:  # longest prefix that fits with the ellipsis
        mid = (lo + hi + 1) // 2
        if cv2.getTextSize(text[:mid] + "...", font, _FONT_SCALE, 1)[0][0] <= width:
            lo = mid
        else:
            hi = mid - 1
    return text[:lo] + "..."


def draw_caption(caption: Caption, width: int, height: int = CAPTION_HEIGHT) -> np.ndarray:
    """The caption strip: uint8 RGB (height, width, 3), white text on near-black."""
    import cv2

    img = np.full((height, width, 3), 24, np.uint8)
    colors = ((255, 230, 120), (255, 255, 255), (150, 230, 150))
    for i, (line, color) in enumerate(zip(caption, colors, strict=True)):
        y = _MARGIN + 14 + i * _LINE_STEP
        cv2.putText(
            img,
            _fit(line, width - 2 * _MARGIN),
            (_MARGIN, y),
            cv2.FONT_HERSHEY_SIMPLEX,
            _FONT_SCALE,
            color,
            1,
            cv2.LINE_AA,
        )
    return img


def draw_placeholder(height: int, width: int, text: str = PLACEHOLDER_TEXT) -> np.ndarray:
    """The down panel before the first look-down: dark grey with ``text`` centred."""
    import cv2

    img = np.full((height, width, 3), 60, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), _ = cv2.getTextSize(text, font, 0.9, 2)
    cv2.putText(
        img,
        text,
        ((width - tw) // 2, (height + th) // 2),
        font,
        0.9,
        (220, 220, 220),
        2,
        cv2.LINE_AA,
    )
    return img


def label_panel(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` (modified in place and returned) with ``text`` on a dark box at its top left."""
    import cv2

    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, _FONT_SCALE, 1)
    cv2.rectangle(img, (0, 0), (tw + 2 * _MARGIN, th + base + 12), (24, 24, 24), -1)
    cv2.putText(img, text, (_MARGIN, th + 6), font, _FONT_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
    return img
