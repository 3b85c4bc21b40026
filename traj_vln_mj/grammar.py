"""The plan grammar: stage-1 actions and stage-2 pixel trajectories, as text.

Stage 1 (the paper's first conversation turn) answers exactly one of::

    STOP            -> Stop()
    ↓               -> LookDown()
    ←←← / →→        -> Turn(steps)   (each arrow is a 15 degree turn; ← is left = +yaw)

Stage 2 answers a pixel trajectory drawn from the bottom centre of the down-looking image, near to
far::

    [u1,v1] [u2,v2] ... [uk,vk]

with u normalized by the image width and v by the height. With the default ``scale=1.0`` the
numbers are floats in [0, 1] (written with 3 decimals); with e.g. ``scale=1000`` they are integers
in [0, 1000]. Surrounding whitespace and whitespace between tokens are tolerated; anything else
(empty answers, NaN, values out of range, unbalanced brackets, trailing text) raises
:class:`~traj_vln_mj.errors.PlanParseError` naming what was wrong.

Every planner (teacher or VLM) answers in this text and every answer goes through these parsers.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.errors import PlanParseError

#: One arrow turns the robot by this many degrees (the paper's 15 degrees).
TURN_STEP_DEG = 15.0
STOP_TEXT = "STOP"
LOOK_DOWN_TEXT = "↓"
LEFT_TEXT = "←"
RIGHT_TEXT = "→"
#: Longest run of arrows accepted (a full turn and a half is already nonsense).
MAX_TURN_STEPS = 36


@dataclass(frozen=True)
class Stop:
    """End the episode here."""


@dataclass(frozen=True)
class LookDown:
    """Enter stage 2: look down and draw a trajectory."""


@dataclass(frozen=True)
class Turn:
    """Turn in place by ``steps`` x 15 degrees; positive = left (counter-clockwise, +yaw)."""

    steps: int

    @property
    def angle_rad(self) -> float:
        """Signed turn angle in radians (+ = left)."""
        return math.radians(TURN_STEP_DEG * self.steps)


Stage1Action = Stop | LookDown | Turn


def parse_stage1(text: str) -> Stage1Action:
    """Parse a stage-1 answer: ``STOP``, ``↓`` or a run of one arrow kind."""
    if not isinstance(text, str):
        raise PlanParseError(f"stage-1 answer must be text, got {type(text).__name__}")
    s = text.strip()
    if not s:
        raise PlanParseError("empty stage-1 answer; expected STOP, ↓, or a run of ← or →")
    if s == STOP_TEXT:
        return Stop()
    if s == LOOK_DOWN_TEXT:
        return LookDown()
    arrows = re.sub(r"\s+", "", s)
    if arrows and set(arrows) <= {LEFT_TEXT, RIGHT_TEXT}:
        if len(set(arrows)) > 1:
            raise PlanParseError(
                f"stage-1 answer {_clip(s)} mixes ← and →; expected a run of one arrow kind"
            )
        if len(arrows) > MAX_TURN_STEPS:
            raise PlanParseError(
                f"stage-1 answer has {len(arrows)} arrows; at most {MAX_TURN_STEPS} are accepted"
            )
        sign = 1 if arrows[0] == LEFT_TEXT else -1
        return Turn(sign * len(arrows))
    raise PlanParseError(f"stage-1 answer {_clip(s)} is not STOP, ↓, or a run of ← or →")


def format_stage1(action: Stage1Action) -> str:
    """The canonical text of a stage-1 action (inverse of :func:`parse_stage1`)."""
    if isinstance(action, Stop):
        return STOP_TEXT
    if isinstance(action, LookDown):
        return LOOK_DOWN_TEXT
    if isinstance(action, Turn):
        if action.steps == 0 or abs(action.steps) > MAX_TURN_STEPS:
            raise PlanParseError(
                f"Turn.steps must be in [-{MAX_TURN_STEPS}, -1] or [1, "
                f"{MAX_TURN_STEPS}], got {action.steps}"
            )
        return (LEFT_TEXT if action.steps > 0 else RIGHT_TEXT) * abs(action.steps)
    raise PlanParseError(f"not a stage-1 action: {action!r}")


_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_POINT = re.compile(rf"\[\s*({_NUMBER})\s*,\s*({_NUMBER})\s*\]")


def parse_trajectory(text: str, *, scale: float = 1.0, max_points: int = 64) -> np.ndarray:
    """Parse ``[u1,v1] [u2,v2] ...`` into a (k, 2) float array of coordinates normalized to [0, 1].

    ``scale`` is the value that stands for 1.0 in the text (1.0 for floats, 1000 for an integer
    grid). Raises :class:`PlanParseError` for anything that is not a whitespace-separated list of
    1..``max_points`` bracketed pairs of finite numbers in ``[0, scale]``.
    """
    if not isinstance(text, str):
        raise PlanParseError(f"trajectory answer must be text, got {type(text).__name__}")
    if not scale > 0 or not math.isfinite(scale):
        raise PlanParseError(f"trajectory scale must be a finite number > 0, got {scale}")
    s = text.strip()
    if not s:
        raise PlanParseError("empty trajectory answer; expected [u1,v1] [u2,v2] ...")
    if s.count("[") != s.count("]"):
        raise PlanParseError(
            f"trajectory {_clip(s)} has unbalanced brackets ({s.count('[')} '[' vs "
            f"{s.count(']')} ']')"
        )
    points: list[tuple[float, float]] = []
    pos = 0
    while pos < len(s):
        while pos < len(s) and s[pos].isspace():
            pos += 1
        if pos >= len(s):
            break
        match = _POINT.match(s, pos)
        if match is None:
            rest = s[pos:]
            raise PlanParseError(
                f"trajectory text at character {pos} ({_clip(rest)}) is not a point "
                "[u,v] of two numbers; expected [u1,v1] [u2,v2] ..."
            )
        if points and pos > 0 and not s[pos - 1].isspace():
            raise PlanParseError(f"trajectory points must be separated by whitespace at {pos}")
        u, v = float(match.group(1)), float(match.group(2))
        for name, value in (("u", u), ("v", v)):
            if not math.isfinite(value) or not 0.0 <= value <= scale:
                raise PlanParseError(
                    f"trajectory point {len(points) + 1} has {name}={value:g}"
                    f" outside [0, {scale:g}]"
                )
        points.append((u / scale, v / scale))
        if len(points) > max_points:
            raise PlanParseError(f"trajectory has more than {max_points} points")
        pos = match.end()
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


def format_trajectory(uv_norm: np.ndarray, *, scale: float = 1.0, decimals: int = 3) -> str:
    """Format (k, 2) normalized coordinates as ``[u1,v1] [u2,v2] ...``.

    With ``scale=1`` values are written with ``decimals`` decimals; with an integer ``scale`` >= 10
    and ``decimals=0`` as integers on the ``[0, scale]`` grid.
    """
    pts = np.asarray(uv_norm, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        raise PlanParseError("cannot format an empty trajectory")
    if not np.all(np.isfinite(pts)) or pts.min() < 0 or pts.max() > 1:
        raise PlanParseError("trajectory coordinates must be finite and normalized to [0, 1]")
    vals = np.clip(pts * scale, 0.0, scale)
    if decimals <= 0:
        return " ".join(f"[{int(round(u))},{int(round(v))}]" for u, v in vals)
    return " ".join(f"[{u:.{decimals}f},{v:.{decimals}f}]" for u, v in vals)


def _clip(text: str, limit: int = 40) -> str:
    return repr(text if len(text) <= limit else text[:limit] + "...")
