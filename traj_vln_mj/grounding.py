"""Ground an instruction's object words in a scene's semantic labels (for the teacher's goal).

"walk past the sofa into the kitchen and stop at the counter" -> the scene objects labelled
``sofa`` and ``kitchen counter`` (or ``counter``), in order of mention. The last one is the goal;
the earlier ones are subgoals the teacher passes on the way.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from traj_vln_mj.errors import EpisodeError


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def _singular(word: str) -> str:
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        return word[:-1]
    return word


def ground_instruction(instruction: str, objects: Sequence) -> list:
    """Scene objects named by ``instruction``, in order of first mention.

    An object matches where its full label (singularised words) appears as consecutive words, or
    where its label's last word (the head noun: "kitchen counter" -> "counter") does. Longer
    matches win over shorter ones at the same position. Raises :class:`EpisodeError` listing the
    scene's labels when nothing matches or the instruction is empty.
    """
    if not instruction or not instruction.strip():
        raise EpisodeError("the instruction is empty; say where to go, e.g. 'walk to the sofa'")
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


def object_goal(obj, walkable) -> np.ndarray:
    """A reachable floor point (x, y, 0) next to an object: its centre snapped to free floor."""
    xy = walkable.snap(np.asarray(obj.position, dtype=np.float64)[:2])
    return np.array([xy[0], xy[1], 0.0])
