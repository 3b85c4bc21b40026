"""Ground an instruction's object words in a scene's semantic labels (for the teacher's goal).

"walk past the sofa into the kitchen and stop at the counter" -> the scene objects labelled
``sofa`` and ``kitchen counter`` (or ``counter``), in order of mention. The last one is the goal;
the earlier ones are subgoals the teacher passes on the way.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from traj_vln_mj.errors import EpisodeError, UnreachableGoalError

#: Slack (m) beyond an object's half-diagonal plus the robot radius within which a reachable
#: free cell counts as "next to" the object.
REACH_SLACK_M = 0.5


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def _singular(word: str) -> str:
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        return word[:-1]
    return word


def ground_instruction(
    instruction: str, objects: Sequence, *, walkable=None, start_xy=None
) -> list:
    """Scene objects named by ``instruction``, in order of first mention.

    An object matches where its full label (singularised words) appears as consecutive words, or
    where its label's last word (the head noun: "kitchen counter" -> "counter") does. Longer
    matches win over shorter ones at the same position. Raises :class:`EpisodeError` listing the
    scene's labels when nothing matches or the instruction is empty. With ``walkable`` and
    ``start_xy`` (world m), objects the robot cannot reach from the start (:func:`object_goal`)
    are left out, and :class:`UnreachableGoalError` is raised when all named ones are.
    """
    if not instruction or not instruction.strip():
        raise EpisodeError("the instruction is empty; say where to go, e.g. 'walk to the sofa'")
    if walkable is not None and start_xy is not None:
        ok = [o for o in objects if _reachable_point(o, walkable, start_xy) is not None]
        try:
            return ground_instruction(instruction, ok)
        except EpisodeError:
            named = ground_instruction(instruction, objects)  # raises if nothing is named at all
            raise UnreachableGoalError(
                f"the {', '.join(sorted({o.label for o in named}))} the instruction names cannot "
                "be reached from the start (inside a closed box or a part of the floor no door "
                "leads to); start elsewhere or give --goal X Y"
            ) from None
    words = [_singular(w) for w in _words(instruction)]
    candidates: list[tuple[int, int, int]] = []  # (position, -length, object index)
    for idx, obj in enumerate(objects):
        label = [_singular(w) for w in _words(obj.label)]
        if not label:
            continue
        for patterns in (label, label[-1:]):
            n = len(patterns)
            for pos in range(len(words) - n + 1):
                if words[pos : pos + n] == patterns:
                    candidates.append((pos, -n, idx))
    if not candidates:
        labels = sorted({o.label for o in objects})
        raise EpisodeError(
            f"cannot ground the instruction {instruction!r} in this scene: it names none of its "
            f"objects; known labels: {', '.join(labels) or '(none)'}; or give --goal X Y"
        )
    candidates.sort()
    chosen: list = []
    used_positions: set[int] = set()
    for pos, neg_len, idx in candidates:
        span = set(range(pos, pos - neg_len))
        if span & used_positions:
            continue
        used_positions |= span
        obj = objects[idx]
        if not chosen or chosen[-1] is not obj:
            chosen.append(obj)
    return chosen


def _reachable_point(obj, walkable, start_xy) -> np.ndarray | None:
    """The free cell reachable from ``start_xy`` nearest the object's centre, if next to it.

    "Next to": within the object's half-diagonal + robot radius + :data:`REACH_SLACK_M`, and no
    farther (give or take two cells) than the nearest free cell of any region, so an object
    whose nearest floor is inside a closed box or a pocket belongs to that region, not to the
    floor on the other side of its wall.
    """
    extent = np.asarray(getattr(obj, "extent", (0.0, 0.0, 0.0)), dtype=np.float64)
    reach = 0.5 * float(np.hypot(extent[0], extent[1])) + walkable.robot_radius + REACH_SLACK_M
    centre = np.asarray(obj.position, dtype=np.float64)[:2]
    xy = walkable.snap_reachable(start_xy, centre, max_distance=reach)
    if xy is None:
        return None
    nearest_any = float(np.hypot(*(walkable.snap(centre) - centre)))
    if float(np.hypot(*(xy - centre))) > nearest_any + 2 * walkable.resolution:
        return None
    return xy


def object_goal(obj, walkable, start_xy=None) -> np.ndarray:
    """A reachable floor point (x, y, 0) next to an object: its centre snapped to free floor.

    With ``start_xy`` (world m) the point is the nearest one reachable from the start, within
    the object's half-diagonal + robot radius + :data:`REACH_SLACK_M`; an object reachable only
    from another connected free region raises :class:`UnreachableGoalError`.
    """
    if start_xy is None:
        xy = walkable.snap(np.asarray(obj.position, dtype=np.float64)[:2])
    else:
        xy = _reachable_point(obj, walkable, start_xy)
        if xy is None:
            p = np.asarray(obj.position, dtype=np.float64)
            raise UnreachableGoalError(
                f"the {obj.label} at ({p[0]:.2f}, {p[1]:.2f}) cannot be reached from the start; "
                "no free floor next to it connects to where the robot stands"
            )
    return np.array([xy[0], xy[1], 0.0])
