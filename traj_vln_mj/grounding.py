"""Ground an instruction's object words in a scene's semantic objects (for the teacher's goal).

"walk past the sofa into the kitchen and stop at the counter" -> the scene objects labelled
``sofa`` and ``kitchen counter`` (or ``counter``), in order of mention. The last one is the goal;
the earlier ones are subgoals the teacher passes on the way.

Objects with the same label are told apart by their attributes (:func:`object_attributes`):

- colour: the nearest of the eleven basic colour terms (Berlin & Kay: black, white, red, green,
  yellow, blue, brown, orange, pink, purple, grey) to the object's sRGB colour
  (:func:`colour_term`);
- size: ``big`` / ``large`` pick the largest (AABB volume) of the objects with that label,
  ``small`` / ``little`` the smallest;
- room: the layout room it stands in (its own ``room``, else the room containing its position).

An attribute word counts for a mention when it stands in the words just before the label ("the
big blue box") or, for a room, just before or after it ("the plant in the kitchen", "the kitchen
plant"). When a mention still matches several objects equally, :class:`AmbiguousGroundingError`
lists the candidates with their positions and attributes.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any

import numpy as np

from traj_vln_mj.errors import EpisodeError, UnreachableGoalError

if TYPE_CHECKING:
    from traj_vln_mj.scene.objects import Room, SemanticObject
    from traj_vln_mj.scene.walkable import WalkableGrid

#: Slack (m) beyond an object's half-diagonal plus the robot radius within which a reachable
#: free cell counts as "next to" the object.
REACH_SLACK_M = 0.5


class AmbiguousGroundingError(EpisodeError):
    """An instruction's object mention matches several scene objects equally."""


class ColourTerm(StrEnum):
    """The eleven basic colour terms of English (Berlin & Kay 1969)."""

    BLACK = "black"
    WHITE = "white"
    RED = "red"
    GREEN = "green"
    YELLOW = "yellow"
    BLUE = "blue"
    BROWN = "brown"
    ORANGE = "orange"
    PINK = "pink"
    PURPLE = "purple"
    GREY = "grey"


#: CIELAB chroma below which a colour is achromatic (black, grey or white by lightness).
ACHROMATIC_CHROMA = 12.0
#: Lightness bounds of the achromatic terms: black below the first, white above the second.
ACHROMATIC_LIGHTNESS = (25.0, 85.0)
#: Prototype (L*, C*, hue angle deg) of each chromatic term in CIELAB (D65).
CHROMATIC_PROTOTYPES: dict[ColourTerm, tuple[float, float, float]] = {
    ColourTerm.RED: (45.0, 70.0, 35.0),
    ColourTerm.PINK: (75.0, 35.0, 0.0),
    ColourTerm.ORANGE: (70.0, 80.0, 65.0),
    ColourTerm.BROWN: (40.0, 35.0, 65.0),
    ColourTerm.YELLOW: (88.0, 80.0, 100.0),
    ColourTerm.GREEN: (55.0, 55.0, 140.0),
    ColourTerm.BLUE: (40.0, 60.0, 295.0),
    ColourTerm.PURPLE: (35.0, 50.0, 330.0),
}
#: Weights of the lightness and chroma differences and radius (CIELAB units) of the hue circle in
#: the distance to a prototype: hue dominates, so a desaturated blue is blue, not grey or brown.
_W_LIGHTNESS, _W_CHROMA, _HUE_RADIUS = 0.5, 0.5, 60.0

SIZE_WORDS = {"big": "largest", "large": "largest", "small": "smallest", "little": "smallest"}
_COLOUR_WORDS = {t.value: t for t in ColourTerm} | {"gray": ColourTerm.GREY}
_BEFORE = 3  # attribute words looked for before a label
_AFTER = 4  # room words looked for after a label ("... in the far corner of the kitchen")


def srgb_to_lab(rgb: Sequence[float]) -> tuple[float, float, float]:
    """sRGB 0-255 -> CIELAB (L*, a*, b*), D65 white."""
    c = np.clip(np.asarray(rgb, dtype=np.float64).reshape(3) / 255.0, 0.0, 1.0)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array(
        [
            [0.4124564, 0.3575761, 0.1804375],
            [0.2126729, 0.7151522, 0.0721750],
            [0.0193339, 0.1191920, 0.9503041],
        ]
    )
    xyz = m @ lin / np.array([0.95047, 1.0, 1.08883])
    e = 216 / 24389
    f = np.where(xyz > e, np.cbrt(xyz), (24389 / 27 * xyz + 16) / 116)
    return (float(116 * f[1] - 16), float(500 * (f[0] - f[1])), float(200 * (f[1] - f[2])))


def colour_term(rgb: Sequence[float]) -> ColourTerm:
    """The basic colour term (:class:`ColourTerm`) nearest to an sRGB 0-255 colour.

    Achromatic (CIELAB chroma < :data:`ACHROMATIC_CHROMA`): black, grey or white by lightness.
    Otherwise the chromatic prototype (:data:`CHROMATIC_PROTOTYPES`) nearest in
    ``sqrt((wL dL)^2 + (wC dC)^2 + (2 R sin(dh / 2))^2)``.
    """
    lightness, a, b = srgb_to_lab(rgb)
    chroma = math.hypot(a, b)
    if chroma < ACHROMATIC_CHROMA:
        if lightness < ACHROMATIC_LIGHTNESS[0]:
            return ColourTerm.BLACK
        return ColourTerm.WHITE if lightness > ACHROMATIC_LIGHTNESS[1] else ColourTerm.GREY
    hue = math.degrees(math.atan2(b, a)) % 360.0

    def distance(proto: tuple[float, float, float]) -> float:
        dh = 2 * _HUE_RADIUS * math.sin(math.radians(hue - proto[2]) / 2)
        dl, dc = _W_LIGHTNESS * (lightness - proto[0]), _W_CHROMA * (chroma - proto[1])
        return dl * dl + dc * dc + dh * dh

    return min(CHROMATIC_PROTOTYPES, key=lambda t: distance(CHROMATIC_PROTOTYPES[t]))


@dataclass(frozen=True)
class ObjectAttributes:
    """What an instruction may say about an object besides its label.

    ``colour``: basic colour term, None when the object has no colour. ``size``: ``"largest"`` /
    ``"smallest"`` among the objects with its label (None for a single object, or a tie);
    ``volume``: AABB volume m^3. ``room``: the room it stands in, or None.
    """

    colour: ColourTerm | None
    size: str | None
    volume: float
    room: str | None


def _room_of(obj: SemanticObject, rooms: Sequence[Room]) -> str | None:
    if getattr(obj, "room", None):
        return obj.room
    xy = np.asarray(obj.position, dtype=np.float64)[:2]
    for r in rooms:
        if r.contains(xy):
            return r.name
    return None


def object_attributes(objects: Sequence, rooms: Sequence = ()) -> list[ObjectAttributes]:
    """Attributes of every object (same order), sizes compared within each label.

    ``rooms``: the scene's :class:`~traj_vln_mj.scene.objects.Room` footprints, for objects
    whose ``room`` is not set.
    """
    volumes = [float(np.prod(np.asarray(o.extent, dtype=np.float64))) for o in objects]
    by_label: dict[str, list[int]] = {}
    for k, o in enumerate(objects):
        by_label.setdefault(o.label, []).append(k)
    size: dict[int, str] = {}
    for idx in by_label.values():
        if len(idx) < 2:
            continue
        vols = [volumes[k] for k in idx]
        for word, target in (("largest", max(vols)), ("smallest", min(vols))):
            hits = [k for k, v in zip(idx, vols, strict=True) if math.isclose(v, target)]
            if len(hits) == 1:
                size[hits[0]] = word
    out = []
    for k, o in enumerate(objects):
        color = getattr(o, "color", None)
        out.append(
            ObjectAttributes(
                colour=None if color is None else colour_term(color),
                size=size.get(k),
                volume=volumes[k],
                room=_room_of(o, rooms),
            )
        )
    return out


def describe(obj: SemanticObject, attributes: ObjectAttributes) -> str:
    """One line naming an object: ``blue box at (4.50, 2.00) in room, largest``."""
    words = " ".join(w for w in (attributes.colour, obj.label) if w)
    x, y = np.asarray(obj.position, dtype=np.float64)[:2]
    text = f"{words} at ({x:.2f}, {y:.2f})"
    if attributes.room:
        text += f" in {attributes.room}"
    if attributes.size:
        text += f", {attributes.size}"
    return text


def grounding_record(objects: Sequence, scene_objects: Sequence, rooms: Sequence = ()) -> list:
    """JSON-ready records of grounded ``objects`` (label, position, colour, size, room)."""
    attrs = object_attributes(scene_objects, rooms)
    index = {id(o): k for k, o in enumerate(scene_objects)}
    out: list[dict[str, Any]] = []
    for o in objects:
        a = attrs[index[id(o)]]
        out.append(
            {
                "label": o.label,
                "position": [round(float(v), 4) for v in np.asarray(o.position)[:3]],
                "colour": None if a.colour is None else str(a.colour),
                "size": a.size,
                "room": a.room,
                "description": describe(o, a),
            }
        )
    return out


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


def _singular(word: str) -> str:
    if word.endswith("ies") and len(word) > 4:
        return word[:-3] + "y"
    if word.endswith(("xes", "ches", "shes")) and len(word) > 4:
        return word[:-2]
    if word.endswith("s") and not word.endswith("ss") and len(word) > 3:
        return word[:-1]
    return word


def _contains(words: Sequence[str], phrase: Sequence[str]) -> bool:
    n = len(phrase)
    return n > 0 and any(list(words[i : i + n]) == list(phrase) for i in range(len(words) - n + 1))


def _resolve(
    mention: str,
    candidates: list[int],
    exact: set[int],
    before: list[str],
    after: list[str],
    objects: Sequence,
    attrs: list[ObjectAttributes],
    room_names: list[str],
) -> int:
    """The one object a mention names, using the attribute words around it."""
    pool = list(candidates)
    said: list[str] = []
    colours = {_COLOUR_WORDS[w] for w in before if w in _COLOUR_WORDS}
    if colours and len(pool) > 1:
        said += sorted(colours)
        pool = [k for k in pool if attrs[k].colour in colours]
    sizes = {SIZE_WORDS[w] for w in before if w in SIZE_WORDS}
    if len(sizes) == 1 and len(pool) > 1:
        (want,) = sizes
        said.append(want)
        vols = [attrs[k].volume for k in pool]
        target = max(vols) if want == "largest" else min(vols)
        pool = [k for k, v in zip(pool, vols, strict=True) if math.isclose(v, target)]
    rooms = [r for r in room_names if _contains(after, r.split()) or _contains(before, r.split())]
    if rooms and len(pool) > 1:
        said += rooms
        in_room = [k for k in pool if attrs[k].room in rooms]
        pool = in_room or pool
    if len(pool) > 1 and any(k in exact for k in pool):
        pool = [k for k in pool if k in exact]  # "the rug": a rug before the "runner rug"
    if len(pool) == 1:
        return pool[0]
    what = f" ({', '.join(said)})" if said else ""
    if pool:
        head = f"the instruction's {mention!r}{what} matches {len(pool)} objects equally"
    else:
        pool = candidates
        head = f"the instruction's {mention!r}{what} matches none of the {len(pool)} candidates"
    listing = "; ".join(describe(objects[k], attrs[k]) for k in pool)
    raise AmbiguousGroundingError(
        f"{head}: {listing}; name its colour, size (big/small) or room, or give --goal X Y"
    )


def ground_instruction(
    instruction: str,
    objects: Sequence,
    rooms: Sequence = (),
    *,
    walkable: WalkableGrid | None = None,
    start_xy: np.ndarray | Sequence[float] | None = None,
) -> list:
    """Scene objects named by ``instruction``, in order of first mention.

    An object matches where its full label (singularised words) appears as consecutive words, or
    where its label's last word (the head noun: "kitchen counter" -> "counter") does; longer
    matches win over shorter ones at the same position. Objects sharing the matched words are
    told apart by colour, size and room words (module doc), then full labels win over head
    nouns ("the rug" is a rug rather than the "runner rug").
    Raises :class:`EpisodeError` listing the scene's labels when nothing matches or the
    instruction is empty, :class:`AmbiguousGroundingError` listing the candidates with their
    positions when a mention still matches several objects. With ``walkable`` and ``start_xy``
    (world m), objects the robot cannot reach from the start (:func:`object_goal`) are left out
    (sizes are then compared among the reachable ones), and :class:`UnreachableGoalError` is
    raised when all named ones are.
    """
    if not instruction or not instruction.strip():
        raise EpisodeError("the instruction is empty; say where to go, e.g. 'walk to the sofa'")
    if walkable is not None and start_xy is not None:
        ok = [o for o in objects if _reachable_point(o, walkable, start_xy) is not None]
        try:
            return ground_instruction(instruction, ok, rooms)
        except AmbiguousGroundingError:
            raise
        except EpisodeError:
            named = ground_instruction(instruction, objects, rooms)  # raises if none is named
            raise UnreachableGoalError(
                f"the {', '.join(sorted({o.label for o in named}))} the instruction names cannot "
                "be reached from the start (inside a closed box or a part of the floor no door "
                "leads to); start elsewhere or give --goal X Y"
            ) from None
    words = [_singular(w) for w in _words(instruction)]
    spans: dict[tuple[int, int], list[tuple[int, int]]] = {}  # (pos, n) -> [(exact, index)]
    for idx, obj in enumerate(objects):
        label = [_singular(w) for w in _words(obj.label)]
        if not label:
            continue
        for whole, pattern in ((1, label), (0, label[-1:])):
            n = len(pattern)
            for pos in range(len(words) - n + 1):
                if words[pos : pos + n] == pattern:
                    spans.setdefault((pos, n), []).append((whole, idx))
    if not spans:
        labels = sorted({o.label for o in objects})
        raise EpisodeError(
            f"cannot ground the instruction {instruction!r} in this scene: it names none of its "
            f"objects; known labels: {', '.join(labels) or '(none)'}; or give --goal X Y"
        )
    chosen_spans: list[tuple[int, int]] = []
    used: set[int] = set()
    for pos, n in sorted(spans, key=lambda s: (s[0], -s[1])):
        span = set(range(pos, pos + n))
        if not span & used:
            used |= span
            chosen_spans.append((pos, n))
    attrs = object_attributes(objects, rooms)
    room_names = sorted(
        {" ".join(_singular(w) for w in _words(a.room)) for a in attrs if a.room}
        | {" ".join(_singular(w) for w in _words(r.name)) for r in rooms},
        key=len,
        reverse=True,
    )
    chosen: list = []
    for k, (pos, n) in enumerate(chosen_spans):
        hits = spans[(pos, n)]
        candidates = list(dict.fromkeys(i for _, i in hits))
        exact = {i for e, i in hits if e}
        prev_end = chosen_spans[k - 1][0] + chosen_spans[k - 1][1] if k else 0
        next_start = chosen_spans[k + 1][0] if k + 1 < len(chosen_spans) else len(words)
        before = words[max(prev_end, pos - _BEFORE) : pos]
        after = words[pos + n : min(next_start, pos + n + _AFTER)]
        mention = " ".join(words[pos : pos + n])
        pick = _resolve(mention, candidates, exact, before, after, objects, attrs, room_names)
        obj = objects[pick]
        if not chosen or chosen[-1] is not obj:
            chosen.append(obj)
    return chosen


def _reachable_point(
    obj: SemanticObject, walkable: WalkableGrid, start_xy: np.ndarray | Sequence[float]
) -> np.ndarray | None:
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


def object_goal(
    obj: SemanticObject,
    walkable: WalkableGrid,
    start_xy: np.ndarray | Sequence[float] | None = None,
) -> np.ndarray:
    """A reachable floor point (x, y, 0) next to an object: its centre snapped to free floor.

    With ``start_xy`` (world m) the point is the nearest one reachable from the start, within
    the object's half-diagonal + robot radius + :data:`REACH_SLACK_M`; an object reachable only
    from another connected free region raises :class:`UnreachableGoalError`.
    """
    if start_xy is None:
        xy = walkable.snap(np.asarray(obj.position, dtype=np.float64)[:2])
    else:
        reachable = _reachable_point(obj, walkable, start_xy)
        if reachable is None:
            p = np.asarray(obj.position, dtype=np.float64)
            raise UnreachableGoalError(
                f"the {obj.label} at ({p[0]:.2f}, {p[1]:.2f}) cannot be reached from the start; "
                "no free floor next to it connects to where the robot stands"
            )
        xy = reachable
    return np.array([xy[0], xy[1], 0.0])
