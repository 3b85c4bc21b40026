"""Which way is up in a mesh file, and is its scale plausible: detected from the geometry.

All cues are computed in the FILE frame and ignore the sign of face normals (scans have flipped
or double-sided faces), using horizontal faces only: faces whose unit normal n has
``|n . a| >= cos 25 deg`` for a candidate axis a, weighted by area, binned by their height
``h = centroid . a`` into bins of 1 % of the extent along a.

- **Axis** (x, y or z, unsigned). A floor is the largest flat surface of an indoor scene, and
  things stand on it. ``plane_a`` = the largest footprint (area of the projection along a,
  sampled on a 48 x 48 grid, so both faces of a slab or a thick wall count once) of the
  horizontal faces within 3 adjacent bins (the 3 heaviest windows tried); ``score_a = plane_a *
  (0.25 + |sign_a|)`` with the sign score below, so an axis whose two ends look alike and on
  whose planes nothing rests (a pair of walls) counts less. The axis is the best score;
  ``axis_confidence = 1 - second / best``.
- **Sign** (``sign_a`` in [-1, 1], flips exactly with the axis): the mean of the available cues
  (i) *ends*: ``(low - high) / (low + high)`` of the horizontal area in the lowest and highest
  10 % of the extent (a floor at the bottom, an open top or a smaller ceiling); (ii) *support*:
  things rest on floors, so the small horizontal faces (table tops, seats, beds: those more than
  4 bins from every big plane, a bin with >= 25 % of the largest bin's area; nearer ones are
  structure such as slab edges and wall tops) lie nearer the big plane below them than the one
  above (+1 each, -1 the other way, area-weighted; none above counts as nearer below).
  ``sign_confidence = |sign_a|``.
- ``confidence = min(axis_confidence, sign_confidence)``; below :data:`AMBIGUOUS_BELOW` the result
  is reported as ambiguous (the caller warns and names how to override).

A genuinely symmetric scene (an empty closed box with floor and ceiling alike) has no sign cue;
it is reported ambiguous with the positive axis (a sign score above ``-AMBIGUOUS_BELOW`` reads as
+: negative up axes are rare). glTF is y-up by specification: the caller keeps
+y unless the detection is a different axis with ``axis_confidence >=``
:data:`GLTF_OVERRIDE_CONFIDENCE` (habitat's z-up stage GLBs), or -y with ``sign_confidence >=``
:data:`GLTF_OVERRIDE_CONFIDENCE`.

Scale: the floor (the largest plane, in metres after ``scale``) should be between
:data:`PLAUSIBLE_FLOOR_M` across; otherwise the power of ten bringing it nearest 5 m is suggested.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

UpAxis = Literal["x", "y", "z", "-x", "-y", "-z"]
UpAxisChoice = Literal["auto", "x", "-x", "y", "-y", "z", "-z"]
UP_AXES: tuple[str, ...] = get_args(UpAxis)
UP_AXIS_CHOICES: tuple[str, ...] = get_args(UpAxisChoice)

HORIZONTAL_COS = math.cos(math.radians(25.0))
BIN_FRACTION = 0.01
END_FRACTION = 0.10
BIG_PLANE_FRACTION = 0.25
STRUCTURE_BINS = 4
SIGN_WEIGHT_FLOOR = 0.25
PLANE_CANDIDATES = 3
MAX_FACES = 200_000
AMBIGUOUS_BELOW = 0.3
GLTF_OVERRIDE_CONFIDENCE = 0.5
PLAUSIBLE_FLOOR_M = (1.0, 150.0)
_TYPICAL_FLOOR_M = 5.0


@dataclass(frozen=True)
class UpAxisDetection:
    """What the geometry says about the up axis (file frame).

    axis: the best signed axis; confidence in [0, 1] (min of the two below); axis_confidence:
    how much the best unsigned axis beats the runner-up; sign_confidence: |sign score|;
    runner_up: the second-best signed axis; scores: per signed axis, the axis score times the
    sign (file units squared, larger is better).
    """

    axis: UpAxis
    confidence: float
    axis_confidence: float
    sign_confidence: float
    runner_up: UpAxis
    scores: dict[str, float]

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


def _footprint_area(tris: np.ndarray, k: int, samples: int = 20_000) -> float:
    """Area (file units^2) of the union of triangles' projections along axis k (sampled).

    Points are drawn area-weighted (fixed seed) and binned on a 48 x 48 grid over their extent,
    so the two faces of a slab or a thick wall count once.
    """
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    w = np.linalg.norm(np.cross(e1, e2), axis=1)
    if len(tris) == 0 or w.sum() <= 0:
        return 0.0
    rng = np.random.default_rng(0)
    f = rng.choice(len(tris), size=samples, p=w / w.sum())
    r1, r2 = rng.random(samples), rng.random(samples)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    pts = tris[f, 0] + r1[:, None] * e1[f] + r2[:, None] * e2[f]
    uv = np.delete(pts, k, axis=1)
    lo, hi = uv.min(0), uv.max(0)
    size = np.maximum(hi - lo, 1e-12)
    cells = np.clip(((uv - lo) / size * 48).astype(np.int64), 0, 47)
    occupied = len(np.unique(cells[:, 0] * 48 + cells[:, 1]))
    return float(occupied * size[0] * size[1] / 48**2)


def _axis_cues(
    tris: np.ndarray, h: np.ndarray, w: np.ndarray, k: int, lo: float, hi: float
) -> tuple[float, float]:
    """(sign score in [-1, 1] for +axis k, largest plane footprint) of horizontal faces."""
    extent = max(hi - lo, 1e-12)
    nbins = int(round(1.0 / BIN_FRACTION))
    idx = np.clip(((h - lo) / extent * nbins).astype(np.int64), 0, nbins - 1)
    hist = np.bincount(idx, weights=w, minlength=nbins)
    if not len(w):
        return 0.0, 0.0
    window = np.convolve(hist, np.ones(3), mode="same")
    plane = 0.0
    for b in np.argsort(window)[::-1][:PLANE_CANDIDATES]:
        sel = np.abs(idx - b) <= 1
        plane = max(plane, _footprint_area(tris[sel], k))
    cues = []
    t = (h - lo) / extent
    low, high = float(w[t < END_FRACTION].sum()), float(w[t > 1 - END_FRACTION].sum())
    if low + high > 0:
        cues.append((low - high) / (low + high))
    big_bins = np.nonzero(hist >= BIG_PLANE_FRACTION * hist.max())[0]
    levels = lo + (big_bins + 0.5) * extent / nbins
    near = np.abs(idx[:, None] - big_bins[None, :]).min(1) <= STRUCTURE_BINS
    hs, ws = h[~near], w[~near]  # faces next to a big plane are structure (slab edges, wall tops)
    if ws.sum() > 0:
        below = np.where(levels[None, :] <= hs[:, None], hs[:, None] - levels[None, :], np.inf)
        above = np.where(levels[None, :] >= hs[:, None], levels[None, :] - hs[:, None], np.inf)
        d_below, d_above = below.min(1), above.min(1)
        vote = np.where(d_below < d_above, 1.0, np.where(d_above < d_below, -1.0, 0.0))
        cues.append(float((vote * ws).sum() / ws.sum()))
    return (float(np.mean(cues)) if cues else 0.0), plane


def sample_faces(n_faces: int, most: int | None = None) -> np.ndarray:
    """Indices of at most ``most`` (default :data:`MAX_FACES`) of ``n_faces`` faces: all of them,
    or a fixed-seed uniform sample (area statistics converge long before a million faces)."""
    most = MAX_FACES if most is None else most
    if n_faces <= most:
        return np.arange(n_faces)
    return np.sort(np.random.default_rng(0).choice(n_faces, size=most, replace=False))


def detect_up_axis(triangles: np.ndarray) -> UpAxisDetection:
    """Detect the file's up axis among +-x, +-y, +-z from triangles (F, 3, 3) in the file frame.

    Meshes above :data:`MAX_FACES` faces are judged on a fixed-seed sample of that many faces.
    """
    tris = np.asarray(triangles)
    tris = np.asarray(tris[sample_faces(len(tris))], np.float64)
    unit, area, cen = _face_geometry(tris)
    scores: dict[str, float] = {}
    unsigned: list[tuple[float, str, float]] = []
    for k, name in enumerate("xyz"):
        horiz = np.abs(unit[:, k]) >= HORIZONTAL_COS
        lo, hi = float(cen[:, k].min()), float(cen[:, k].max())
        sign, plane = _axis_cues(tris[horiz], cen[horiz, k], area[horiz], k, lo, hi)
        score = plane * (SIGN_WEIGHT_FLOOR + abs(sign))
        unsigned.append((score, name, sign))
        scores[name] = score if sign >= 0 else -score
        scores[f"-{name}"] = -scores[name]
    unsigned.sort(reverse=True)
    (best, name, sign), (second, name2, sign2) = unsigned[0], unsigned[1]
    axis_conf = 1.0 - second / best if best > 0 else 0.0
    negative = sign <= -AMBIGUOUS_BELOW  # an unclear sign reads as + (negative ups are rare)
    axis = f"-{name}" if negative else name
    # runner-up: the same axis flipped when the sign is the weaker call, else the second axis
    flipped = name if negative else f"-{name}"
    other = f"-{name2}" if sign2 <= -AMBIGUOUS_BELOW else name2
    runner = flipped if abs(sign) < axis_conf else other
    return UpAxisDetection(
        axis=axis,  # type: ignore[arg-type]
        confidence=float(min(axis_conf, abs(sign))),
        axis_confidence=float(axis_conf),
        sign_confidence=float(abs(sign)),
        runner_up=runner,  # type: ignore[arg-type]
        scores={k: round(v, 6) for k, v in scores.items()},
    )


def choose_up_axis(
    detection: UpAxisDetection, format_default: str | None
) -> tuple[str, Literal["detected", "format"]]:
    """The axis to use and why: the detection, or the format's (glTF: +y) unless overruled.

    With a format default (glTF's +y) the detection wins only when it is confident enough
    (:data:`GLTF_OVERRIDE_CONFIDENCE`, see the module docstring).
    """
    if format_default is None:
        return detection.axis, "detected"
    d = detection
    base = d.axis.lstrip("-")
    if base != format_default.lstrip("-"):
        strong = d.axis_confidence >= GLTF_OVERRIDE_CONFIDENCE
    else:
        strong = d.axis == format_default or d.sign_confidence >= GLTF_OVERRIDE_CONFIDENCE
    return (d.axis, "detected") if strong else (format_default, "format")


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
    triangles_file: np.ndarray, requested: str | None, format_default: str | None, source: str
) -> tuple[str, PlacementSource, UpAxisDetection | None, list[str]]:
    """(up axis, why, detection, warnings) for a file: ``requested`` wins unless "auto"/None.

    ``source`` names the file in warnings; the warnings say how to override.
    """
    if requested not in (None, "auto"):
        return requested, "given", None, []  # type: ignore[return-value]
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
    elif why == "detected" and det.ambiguous:
        notes.append(
            f"{source}: the up axis is ambiguous from the geometry: {axis} (confidence "
            f"{det.confidence:.2f}), next {det.runner_up}; if the floor is wrong, "
            + how.format(a=det.runner_up)
        )
    return axis, why, det, notes
