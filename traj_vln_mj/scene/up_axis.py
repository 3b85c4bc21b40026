"""Which way is up in a mesh file, and is its scale plausible: detected from the geometry.

All cues are computed in the FILE frame, for each unsigned axis a (x, y, z), on at most
:data:`MAX_FACES` faces (a fixed-seed sample). *Horizontal* faces for a are those with
``|n . a| >= cos 25 deg``; they are binned by height ``h = centroid . a`` into bins of 1 % of the
extent (0.5-99.5 percentile box of the centroids, so stray fragments do not stretch it).
Footprints are counted on a 48 x 48 grid over the box seen along a from area-weighted surface
samples, so both faces of a slab or a thick wall count once and holes count as holes.

- **Big planes** (floors, ceilings, slabs, walls along a): windows of 3 bins with >= 25 % of the
  heaviest window's area whose footprint is >= 40 % of the largest such footprint (a
  bookcase's shelf boards are things, not storeys). Faces within 4 bins of a big plane are
  *structure*; *things* are faces that are structure along no axis and do not lie (seen along
  a) inside the outline of the planes that stand along a (walls, door reveals, wall tops).
- **Cues**, each in [-1, 1], + for the + axis, sign-flipping with it:
  *ends*: ``(low - high) / (low + high)`` of the footprints of the horizontal faces in the lower
  and the upper half (an open top, a partial ceiling; the floor hidden under furniture is filled
  by the furniture's tops); *support*: small horizontal faces of things nearer the big plane
  below them than the one above vote +1 (area-weighted: things rest on floors); *low*: things'
  area in the lower minus the upper half (10-90 % band); *facing*: the mean sign of ``n . a`` of
  the things' horizontal faces (scans see tops, not undersides; 0 for double-sided or closed
  meshes); *door*: doorways found in the big planes that contain a, i.e. openings that reach
  the floor's edge, stop under a lintel, are taller than 60 % of the wall and at most 0.6 times
  as wide as high, ``(n_+ - n_-) / (n_+ + n_-)``.
- **Scores**: per signed axis, ``PLANE_WEIGHT * ln(plane / largest plane)`` (the floor is a big
  flat surface; the plane is the largest big plane's footprint) ``+- sum(w_c * atanh(cue_c))``
  (cues clipped to +-:data:`CUE_CLIP`, so that no one cue can be surer than that: a room
  furnished along one wall looks, to *support* and *low*, as if that wall were the floor; weights
  :data:`CUE_WEIGHTS`), +0.05 for positive axes (negative ups are rarer). The scores are
  log-odds: ``p = softmax(scores)`` over the six axes.
- ``confidence = p(best) - p(runner-up)`` (0 for a tie, 1 when one axis takes all);
  ``axis_confidence`` the same for the unsigned axes (both signs summed), ``sign_confidence =
  (p(a) - p(-a)) / (p(a) + p(-a))`` of the best axis. The weights and the clip were chosen on
  the generated scan-like rooms of ``tests/_scene_scans.py`` (also with other seeds and the
  doors shut) so that none is detected wrong with a confidence of 0.3 or more and the others
  reach 0.8 (docs/scenes.md lists their confidences).

Decision (:func:`place`): an axis the caller names (option, scene.toml, ``--up-axis``) is used
as is. glTF is y-up by specification: +y stands unless another axis (or -y) is detected with
``confidence >=`` :data:`GLTF_OVERRIDE_CONFIDENCE` (habitat's z-up stage GLBs); a weaker
disagreement warns. A file without a convention (OBJ, PLY, STL) uses the detection, and one with
``confidence <`` :data:`AMBIGUOUS_BELOW` is refused (:class:`AmbiguousUpAxisError`, one line
naming the two likeliest axes and the ``--up-axis`` to pass) instead of running on a guess.

Scale: the floor (the largest plane, in metres after ``scale``) should be between
:data:`PLAUSIBLE_FLOOR_M` across; otherwise the power of ten bringing it nearest 5 m is suggested.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple, get_args

import numpy as np

from traj_vln_mj.scene.errors import AmbiguousUpAxisError

UpAxis = Literal["x", "y", "z", "-x", "-y", "-z"]
UpAxisChoice = Literal["auto", "x", "-x", "y", "-y", "z", "-z"]
UP_AXES: tuple[str, ...] = get_args(UpAxis)
UP_AXIS_CHOICES: tuple[str, ...] = get_args(UpAxisChoice)

HORIZONTAL_COS = math.cos(math.radians(25.0))
BIN_FRACTION = 0.01
END_FRACTION = 0.10
BIG_PLANE_FRACTION = 0.25
STRUCTURE_BINS = 4
MAX_FACES = 200_000
AMBIGUOUS_BELOW = 0.3
GLTF_OVERRIDE_CONFIDENCE = 0.8
CUE_CLIP = 0.7
PLANE_WEIGHT = 2.0
POSITIVE_PRIOR = 0.05
BIG_PLANE_COVER = 0.4
GRID_CELLS = 48
SURFACE_SAMPLES = 40_000
DOOR_SAMPLES = 12_000
DOOR_CELLS = 40
DOOR_MIN_HEIGHT = 0.6
DOOR_JAMB = 0.2
DOOR_MAX_ASPECT = 0.6
CUE_WEIGHTS = {"ends": 5.0, "support": 4.0, "low": 3.0, "facing": 1.0, "door": 4.0}
PLAUSIBLE_FLOOR_M = (1.0, 150.0)
_TYPICAL_FLOOR_M = 5.0


@dataclass(frozen=True)
class UpAxisDetection:
    """What the geometry says about the up axis (file frame).

    axis: the likeliest signed axis; confidence in [0, 1]: its probability minus the
    runner-up's; axis_confidence: the same for the unsigned axes; sign_confidence: how much
    ``axis`` beats its opposite; runner_up: the second likeliest signed axis; scores: per signed
    axis, half its log-odds against its opposite (flips sign with the axis); probabilities: per
    signed axis, the softmax of the full scores (None in records written before importer
    version 6). See the module doc.
    """

    axis: UpAxis
    confidence: float
    axis_confidence: float
    sign_confidence: float
    runner_up: UpAxis
    scores: dict[str, float]
    probabilities: dict[str, float] | None = None

    @property
    def ambiguous(self) -> bool:
        """Whether the confidence is below :data:`AMBIGUOUS_BELOW`."""
        return self.confidence < AMBIGUOUS_BELOW


@dataclass(frozen=True)
class ScaleCheck:
    """Floor size after scaling: ``floor_across_m`` (largest side of the floor's extent, m).

    suggested_scale: the factor to multiply the current scale by (a power of ten) when the floor
    is outside :data:`PLAUSIBLE_FLOOR_M`, else None.
    """

    floor_across_m: float
    suggested_scale: float | None

    @property
    def plausible(self) -> bool:
        """Whether the floor size is within :data:`PLAUSIBLE_FLOOR_M`."""
        return self.suggested_scale is None


def _face_geometry(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(unit normals (F, 3), areas (F,), centroids (F, 3)) of triangles (F, 3, 3)."""
    t = np.asarray(triangles, np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    a2 = np.linalg.norm(n, axis=1)
    ok = a2 > 0
    unit = np.zeros_like(n)
    unit[ok] = n[ok] / a2[ok, None]
    return unit, 0.5 * a2, t.mean(axis=1)


def _surface_points(tris: np.ndarray, samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (S, 3), their face indices (S,)) drawn area-weighted on triangles (F, 3, 3) with
    a fixed seed; empty arrays when there is no area."""
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    w = np.linalg.norm(np.cross(e1, e2), axis=1)
    if len(tris) == 0 or w.sum() <= 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    f = rng.choice(len(tris), size=samples, p=w / w.sum())
    r1, r2 = rng.random(samples), rng.random(samples)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    return tris[f, 0] + r1[:, None] * e1[f] + r2[:, None] * e2[f], f


class _Grid(NamedTuple):
    """A GRID_CELLS x GRID_CELLS grid over the scene's box seen along axis k (file units)."""

    k: int
    lo: np.ndarray
    size: np.ndarray

    @classmethod
    def along(cls, k: int, box: tuple[np.ndarray, np.ndarray]) -> _Grid:
        """The grid over ``box`` ((lo, hi) corners) seen along axis k."""
        return cls(k, np.delete(box[0], k), np.maximum(np.delete(box[1] - box[0], k), 1e-12))

    def cells(self, pts: np.ndarray) -> np.ndarray:
        """Cell number of each point (S, 3)."""
        uv = np.delete(pts, self.k, axis=1)
        ij = np.clip(((uv - self.lo) / self.size * GRID_CELLS).astype(np.int64), 0, GRID_CELLS - 1)
        return ij[:, 0] * GRID_CELLS + ij[:, 1]

    def area(self, cells: np.ndarray) -> float:
        """Area covered by the distinct cells among ``cells``."""
        return float(len(np.unique(cells)) * self.size[0] * self.size[1] / GRID_CELLS**2)


class _Sheets(NamedTuple):
    """The horizontal faces along one axis, binned by height (bins of BIN_FRACTION of the
    extent), and its big planes."""

    faces: np.ndarray  # indices of the horizontal faces
    idx: np.ndarray  # their bins
    big: np.ndarray  # bins of big planes (floors, ceilings, slabs)
    plane: float  # the largest plane's footprint (file units^2)
    halves: tuple[float, float]  # footprint of the horizontal faces in the lower, upper half


def _axis_sheets(
    k: int,
    horiz: np.ndarray,
    area: np.ndarray,
    cen: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    pts: np.ndarray,
    pts_face: np.ndarray,
) -> _Sheets:
    """Big planes along axis k: windows of 3 bins holding >= BIG_PLANE_FRACTION of the heaviest
    window's area whose footprint is >= BIG_PLANE_COVER of the largest such footprint (so a
    bookcase's shelf boards are things, not storeys)."""
    lo, extent = float(box[0][k]), max(float(box[1][k] - box[0][k]), 1e-12)
    nbins = int(round(1.0 / BIN_FRACTION))
    faces = np.nonzero(horiz)[0]
    idx = np.clip(((cen[faces, k] - lo) / extent * nbins).astype(np.int64), 0, nbins - 1)
    hist = np.bincount(idx, weights=area[faces], minlength=nbins)
    window = np.convolve(hist, np.ones(3), mode="same")
    grid = _Grid.along(k, box)
    bin_of_face = np.full(len(area), -1, np.int64)
    bin_of_face[faces] = idx
    pbin = bin_of_face[pts_face]
    on = pbin >= 0
    pcells, pbin = grid.cells(pts[on]), pbin[on]
    if not len(faces) or window.max() <= 0:
        return _Sheets(faces, idx, idx[:0], 0.0, (0.0, 0.0))
    candidates = np.nonzero(window >= BIG_PLANE_FRACTION * window.max())[0]
    cover = np.array([grid.area(pcells[np.abs(pbin - b) <= 1]) for b in candidates])
    big = candidates[cover >= BIG_PLANE_COVER * cover.max()]
    half = pbin < nbins // 2
    halves = (grid.area(pcells[half]), grid.area(pcells[~half]))
    return _Sheets(faces, idx, big, float(cover.max()), halves)


def _plane_groups(sh: _Sheets) -> list[np.ndarray]:
    """Faces (indices) of each big plane: big bins grouped where they are adjacent."""
    if not len(sh.big):
        return []
    cuts = np.nonzero(np.diff(sh.big) > 1)[0] + 1
    return [
        sh.faces[np.abs(sh.idx[:, None] - g[None, :]).min(1) <= 1] for g in np.split(sh.big, cuts)
    ]


def _doorways(tris: np.ndarray, j: int, seed: int) -> dict[tuple[int, int], int]:
    """Doorways in one big plane along axis j (a wall when the up axis lies in it).

    The plane's faces are sampled onto a DOOR_CELLS x DOOR_CELLS grid over their extent; for each
    in-plane axis k and sign s, a doorway is a run of columns empty from the edge at the s-low
    end of k up to >= DOOR_MIN_HEIGHT of the extent but not all the way (a lintel), with
    columns covered from that edge on both sides, at least 2 cells wide and at most
    DOOR_MAX_ASPECT times as wide as it is high. Returns {(k, s): count} (s = +1 or -1).
    """
    pts, _ = _surface_points(tris, DOOR_SAMPLES, seed)
    out: dict[tuple[int, int], int] = {}
    if not len(pts):
        return out
    lo, size = pts.min(0), np.maximum(pts.max(0) - pts.min(0), 1e-12)
    cell = np.clip(((pts - lo) / size * DOOR_CELLS).astype(np.int64), 0, DOOR_CELLS - 1)
    for k in (a for a in range(3) if a != j):
        (other,) = (a for a in range(3) if a not in (j, k))
        grid = np.zeros((DOOR_CELLS, DOOR_CELLS), bool)  # [u along k, v along other]
        grid[cell[:, k], cell[:, other]] = True
        for s in (1, -1):
            g = grid if s == 1 else grid[::-1]
            empty = np.where(g.any(0), g.argmax(0), DOOR_CELLS)  # empty cells from the edge
            door = (empty >= DOOR_MIN_HEIGHT * DOOR_CELLS) & (empty < DOOR_CELLS)
            edges = np.diff(np.concatenate([[0], door.astype(np.int8), [0]]))
            count = 0
            for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
                if a == 0 or b == DOOR_CELLS or b - a < 2:
                    continue
                closed = max(empty[a - 1], empty[b]) <= DOOR_JAMB * DOOR_CELLS
                wide_m = (b - a) * size[other] / DOOR_CELLS
                high_m = float(empty[a:b].mean()) * size[k] / DOOR_CELLS
                count += int(closed and wide_m <= DOOR_MAX_ASPECT * high_m)
            out[(k, s)] = count
    return out


def _near_big(idx: np.ndarray, big: np.ndarray) -> np.ndarray:
    """Per bin in ``idx``: whether it is within STRUCTURE_BINS of a big plane's bin."""
    if not len(big):
        return np.zeros(len(idx), bool)
    return np.abs(idx[:, None] - big[None, :]).min(1) <= STRUCTURE_BINS


def _clip_cue(x: float) -> float:
    return float(np.clip(x, -1.0, 1.0))


def _support_cue(h: np.ndarray, w: np.ndarray, levels: np.ndarray) -> float | None:
    """Things rest on floors: small horizontal faces (heights h, areas w) nearer the big plane
    (``levels``) below them than the one above vote +1, area-weighted (none above: below)."""
    if w.sum() <= 0 or not len(levels):
        return None
    below = np.where(levels[None, :] <= h[:, None], h[:, None] - levels[None, :], np.inf)
    above = np.where(levels[None, :] >= h[:, None], levels[None, :] - h[:, None], np.inf)
    d_below, d_above = below.min(1), above.min(1)
    vote = np.where(d_below < d_above, 1.0, np.where(d_above < d_below, -1.0, 0.0))
    return float((vote * w).sum() / w.sum())


def _axis_cues(
    k: int,
    sh: _Sheets,
    unit: np.ndarray,
    area: np.ndarray,
    cen: np.ndarray,
    things: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
) -> dict[str, float]:
    """Signed cues in [-1, 1] for +axis k (see the module doc); a cue without data is left out.

    things: per face, whether it is neither structure nor inside the walls seen along k."""
    lo, extent = float(box[0][k]), max(float(box[1][k] - box[0][k]), 1e-12)
    cues: dict[str, float] = {}
    if sum(sh.halves) > 0:
        cues["ends"] = _clip_cue((sh.halves[0] - sh.halves[1]) / sum(sh.halves))
    small = sh.faces[~_near_big(sh.idx, sh.big) & things[sh.faces]]
    levels = lo + (sh.big + 0.5) * extent * BIN_FRACTION
    support = _support_cue(cen[small, k], area[small], levels)
    if support is not None:
        cues["support"] = _clip_cue(support)
    if area[small].sum() > 0:
        facing = (area[small] * np.sign(unit[small, k])).sum() / area[small].sum()
        cues["facing"] = _clip_cue(float(facing))
    t = (cen[:, k] - lo) / extent
    mid = things & (t > END_FRACTION) & (t < 1 - END_FRACTION)
    if area[mid].sum() > 0:
        cues["low"] = _clip_cue(float((area[mid] * np.sign(0.5 - t[mid])).sum() / area[mid].sum()))
    return cues


def sample_faces(n_faces: int, most: int | None = None) -> np.ndarray:
    """Indices of at most ``most`` (default :data:`MAX_FACES`) of ``n_faces`` faces: all of them,
    or a fixed-seed uniform sample (area statistics converge long before a million faces)."""
    most = MAX_FACES if most is None else most
    if n_faces <= most:
        return np.arange(n_faces)
    return np.sort(np.random.default_rng(0).choice(n_faces, size=most, replace=False))


class AxisEvidence(NamedTuple):
    """What the geometry says along one unsigned file axis: ``plane`` the largest horizontal
    plane's footprint (file units^2); ``cues`` name -> value in [-1, 1], + for the + axis."""

    plane: float
    cues: dict[str, float]


def axis_evidence(triangles: np.ndarray) -> dict[str, AxisEvidence]:
    """Per unsigned file axis ("x", "y", "z"): its :class:`AxisEvidence`.

    triangles: (F, 3, 3) file frame; above :data:`MAX_FACES` faces a fixed-seed sample is used.
    """
    tris = np.asarray(triangles)
    tris = np.asarray(tris[sample_faces(len(tris))], np.float64)
    unit, area, cen = _face_geometry(tris)
    box = (np.percentile(cen, 0.5, axis=0), np.percentile(cen, 99.5, axis=0))
    pts, pts_face = _surface_points(tris, SURFACE_SAMPLES)
    horiz = np.abs(unit) >= HORIZONTAL_COS
    sheets = [_axis_sheets(k, horiz[:, k], area, cen, box, pts, pts_face) for k in range(3)]
    structure = np.zeros((len(tris), 3), bool)  # near a big plane along axis k
    for k, sh in enumerate(sheets):
        structure[sh.faces[_near_big(sh.idx, sh.big)], k] = True
    doors = np.zeros((3, 2))  # doorways found per axis k, for +k and -k
    for j, sh in enumerate(sheets):
        for n, faces in enumerate(_plane_groups(sh)):
            for (k, sign), count in _doorways(tris[faces], j, seed=n).items():
                doors[k, 0 if sign == 1 else 1] += count
    out = {}
    for k, (name, sh) in enumerate(zip("xyz", sheets, strict=True)):
        grid = _Grid.along(k, box)
        walls = np.asarray(np.delete(structure, k, axis=1).any(1))  # planes along k
        in_walls = np.isin(grid.cells(cen), grid.cells(pts[walls[pts_face]]))
        things = ~structure.any(1) & ~in_walls
        cues = _axis_cues(k, sh, unit, area, cen, things, box)
        if doors[k].sum() > 0:
            cues["door"] = _clip_cue((doors[k, 0] - doors[k, 1]) / doors[k].sum())
        out[name] = AxisEvidence(sh.plane, cues)
    return out


def axis_scores(evidence: dict[str, AxisEvidence]) -> dict[str, float]:
    """Log-odds score per signed axis: ``PLANE_WEIGHT * ln(plane / largest plane)`` plus (for
    +a) or minus (for -a) the weighted sum of ``atanh(cue)``, plus :data:`POSITIVE_PRIOR` for
    positive axes (negative ups are rare)."""
    best_plane = max(max(e.plane for e in evidence.values()), 1e-12)
    scores: dict[str, float] = {}
    for name, e in evidence.items():
        prior = PLANE_WEIGHT * math.log(max(e.plane, 1e-6 * best_plane) / best_plane)
        signed = sum(
            CUE_WEIGHTS[c] * math.atanh(min(max(v, -CUE_CLIP), CUE_CLIP)) for c, v in e.cues.items()
        )
        scores[name] = prior + signed + POSITIVE_PRIOR
        scores[f"-{name}"] = prior - signed
    return scores


def _opposite(axis: str) -> str:
    return axis[1:] if axis.startswith("-") else f"-{axis}"


def detect_up_axis(triangles: np.ndarray) -> UpAxisDetection:
    """Detect the file's up axis among +-x, +-y, +-z from triangles (F, 3, 3) in the file frame.

    Meshes above :data:`MAX_FACES` faces are judged on a fixed-seed sample of that many faces.
    """
    scores = axis_scores(axis_evidence(triangles))
    top = max(scores.values())
    odds = {a: math.exp(scores[a] - top) for a in UP_AXES}
    total = sum(odds.values())
    p = {a: odds[a] / total for a in UP_AXES}
    best, runner = sorted(UP_AXES, key=lambda a: -p[a])[:2]
    flipped = _opposite(best)
    unsigned = sorted((p[n] + p[f"-{n}"] for n in "xyz"), reverse=True)
    return UpAxisDetection(
        axis=best,  # type: ignore[arg-type]
        confidence=float(p[best] - p[runner]),
        axis_confidence=float(unsigned[0] - unsigned[1]),
        sign_confidence=float((p[best] - p[flipped]) / (p[best] + p[flipped])),
        runner_up=runner,  # type: ignore[arg-type]
        scores={a: round(0.5 * (scores[a] - scores[_opposite(a)]), 6) for a in UP_AXES},
        probabilities={a: round(p[a], 6) for a in UP_AXES},
    )


def choose_up_axis(
    detection: UpAxisDetection, format_default: str | None
) -> tuple[str, Literal["detected", "format"]]:
    """The axis to use and why: the detection, or the format's (glTF: +y) unless overruled.

    With a format default (glTF's +y) the detection wins only when it names another axis (or
    -y) with ``confidence >=`` :data:`GLTF_OVERRIDE_CONFIDENCE`.
    """
    if format_default is None or detection.axis == format_default:
        return detection.axis, "detected"
    if detection.confidence >= GLTF_OVERRIDE_CONFIDENCE:
        return detection.axis, "detected"
    return format_default, "format"


def check_scale(floor_triangles_xy: np.ndarray) -> ScaleCheck:
    """Scale check from the floor's triangles' world xy (..., 2) in metres (after scaling).

    The floor size is the larger side of the 2nd-98th percentile box of its vertices (robust to
    stray triangles).
    """
    pts = np.asarray(floor_triangles_xy, np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return ScaleCheck(0.0, None)
    lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
    across = float(np.max(hi - lo))
    if across <= 0:
        across = float(np.max(pts.max(0) - pts.min(0)))
    if PLAUSIBLE_FLOOR_M[0] <= across <= PLAUSIBLE_FLOOR_M[1] or across <= 0:
        return ScaleCheck(across, None)
    factor = 10.0 ** round(math.log10(_TYPICAL_FLOOR_M / across))
    return ScaleCheck(across, factor)


PlacementSource = Literal["given", "detected", "format"]


@dataclass(frozen=True)
class Placement:
    """How a mesh file was placed in the world: what an import reports to the user.

    up_axis: the file axis mapped to world +z; source: "given" (option/scene.toml/CLI),
    "detected" (from the geometry) or "format" (glTF's +y kept); detection: the geometry's
    verdict (None when the axis was given); floor_across_m and suggested_scale: see
    :class:`ScaleCheck`; warnings: one line each, already naming how to fix them.
    """

    up_axis: str
    source: PlacementSource
    scale: float = 1.0
    detection: UpAxisDetection | None = None
    floor_across_m: float = 0.0
    suggested_scale: float | None = None
    warnings: tuple[str, ...] = ()

    @property
    def confidence(self) -> float | None:
        """The detection's confidence, or None when the axis was given."""
        return None if self.detection is None else self.detection.confidence

    def describe(self) -> str:
        """One line: ``up axis z (detected, confidence 0.97); floor 6.0 m across``."""
        why = {"given": "given", "detected": "detected", "format": "glTF default"}[self.source]
        if self.detection is not None:
            why += f", confidence {self.detection.confidence:.2f}"
            if self.source == "format" and self.detection.axis != self.up_axis:
                why += f"; the geometry suggests {self.detection.axis}"
        return f"up axis {self.up_axis} ({why}); floor {self.floor_across_m:.3g} m across"

    def as_dict(self) -> dict:
        """JSON-ready dict (for episode.json and the import cache)."""
        d = self.detection
        return {
            "up_axis": self.up_axis,
            "source": self.source,
            "scale": self.scale,
            "confidence": None if d is None else round(d.confidence, 4),
            "detection": None
            if d is None
            else {
                "axis": d.axis,
                "confidence": d.confidence,
                "axis_confidence": d.axis_confidence,
                "sign_confidence": d.sign_confidence,
                "runner_up": d.runner_up,
                "scores": d.scores,
                "probabilities": d.probabilities,
            },
            "floor_across_m": round(self.floor_across_m, 4),
            "suggested_scale": self.suggested_scale,
            "warnings": list(self.warnings),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Placement:
        """Inverse of :meth:`as_dict`."""
        det = d.get("detection")
        return cls(
            up_axis=d["up_axis"],
            source=d["source"],
            scale=float(d.get("scale", 1.0)),
            detection=None if det is None else UpAxisDetection(**det),
            floor_across_m=float(d["floor_across_m"]),
            suggested_scale=d.get("suggested_scale"),
            warnings=tuple(d.get("warnings", ())),
        )


def place(
    triangles_file: np.ndarray | None,
    requested: str | None,
    format_default: str | None,
    source: str,
) -> tuple[str, PlacementSource, UpAxisDetection | None, list[str]]:
    """(up axis, why, detection, warnings) for a file: ``requested`` wins unless "auto"/None.

    ``source`` names the file in messages, which say how to override. Raises
    :class:`~traj_vln_mj.scene.errors.AmbiguousUpAxisError` for a file without a convention
    (``format_default`` None: OBJ, PLY, STL) whose detection is ambiguous.
    """
    if requested is not None and requested != "auto":
        return requested, "given", None, []
    if triangles_file is None:
        raise TypeError(f"{source}: the triangles are needed to detect the up axis")
    det = detect_up_axis(triangles_file)
    axis, why = choose_up_axis(det, format_default)
    notes = []
    how = 'pass --up-axis={a} to the run (up_axis = "{a}" in scene.toml [mesh])'
    if why == "format" and det.axis != axis:
        notes.append(
            f"{source}: glTF is y-up, but the geometry suggests {det.axis} (confidence "
            f"{det.confidence:.2f} < {GLTF_OVERRIDE_CONFIDENCE} needed to overrule the file); "
            f"kept y; if the floor stands on its side, " + how.format(a=det.axis)
        )
    elif format_default is None and det.ambiguous:
        raise AmbiguousUpAxisError(ambiguity_message(det, source))
    return axis, why, det, notes


def ambiguity_message(det: UpAxisDetection, source: str) -> str:
    """One line: the file, its two likeliest up axes and how to name the right one."""
    p = det.probabilities or {}
    a, b = det.axis, det.runner_up
    return (
        f"{source}: the up axis cannot be told from the geometry: {a} (p {p.get(a, 0):.2f}) "
        f"or {b} (p {p.get(b, 0):.2f}), confidence {det.confidence:.2f} < {AMBIGUOUS_BELOW}; "
        f"pass --up-axis={a} or --up-axis={b} (run, scene show; up_axis in scene.toml [mesh]; "
        f"ImportOptions(up_axis=...) in Python), whichever puts the floor down"
    )
