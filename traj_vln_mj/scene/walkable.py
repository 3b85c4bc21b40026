"""Walkable floor of a scene: a 2D occupancy grid for the robot's footprint, plus geodesics.

Frame: world xy (z up), metres. Cell ``(i, j)`` = (row, column) has its centre at
``origin + (j * resolution, i * resolution)``, i.e. rows run along +y and columns along +x.

Mechanism (how the robot never passes through walls or furniture): every scene triangle whose
height overlaps the robot's band ``[floor_z + band[0], floor_z + band[1]]`` is clipped to the band
and rasterised into BLOCKED cells; FLOOR cells are those covered by upward-facing triangles within
``floor_tolerance`` of the floor height (small holes of scans closed morphologically). A cell is
FREE when it is floor, and its centre is farther than ``robot_radius`` from every blocked or
non-floor cell centre (Euclidean distance transform). The motion plant moves the base only along
segments for which :meth:`WalkableGrid.segment_free` holds. Geodesic distances come from the
fast-marching method (scikit-fmm) restricted to the free cells of the goal's connected component.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import skfmm
from scipy import ndimage
from skimage import draw

from traj_vln_mj.errors import SceneError
from traj_vln_mj.geometry import resample_path
from traj_vln_mj.scene.errors import NoWalkableFloorError, StartPoseError, UnreachableGoalError

_NEIGHBOURS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
_DIAGONALS = (0, 2, 5, 7)
_DIAGONAL_SIDES = {0: (1, 3), 2: (1, 4), 5: (3, 6), 7: (4, 6)}  # orthogonal neighbours' indices


@dataclass(frozen=True)
class WalkableParams:
    """Grid construction parameters (metres).

    resolution: cell side. robot_radius: obstacle inflation. height_band: (low, high) above the
    floor in which geometry blocks the robot. floor_tolerance: |z - floor_z| of floor triangles.
    close_holes: radius of the morphological closing of the floor mask (scan holes).
    """

    resolution: float = 0.05
    robot_radius: float = 0.25
    height_band: tuple[float, float] = (0.05, 1.4)
    floor_tolerance: float = 0.04
    close_holes: float = 0.1


# ----------------------------------------------------------------------------- rasterisation


def _clip_polygon_z(poly: np.ndarray, z: float, keep_above: bool) -> np.ndarray:
    """Sutherland-Hodgman clip of a 3D polygon (K, 3) against the plane z = const."""
    out = []
    n = len(poly)
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        pin = p[2] >= z if keep_above else p[2] <= z
        qin = q[2] >= z if keep_above else q[2] <= z
        if pin:
            out.append(p)
        if pin != qin:
            t = (z - p[2]) / (q[2] - p[2])
            out.append(p + t * (q - p))
    return np.asarray(out).reshape(-1, 3)


def rasterize_triangles(
    tris: np.ndarray,
    shape: tuple[int, int],
    origin: np.ndarray,
    resolution: float,
    z_range: tuple[float, float] | None = None,
) -> np.ndarray:
    """Bool (H, W) mask of the cells touched by the xy footprint of triangles (F, 3, 3), world m.

    With ``z_range`` each triangle is first clipped to z_lo <= z <= z_hi. Triangles smaller than
    two cells mark the cells of their vertices, edge midpoints and centroid (vectorised; those
    within half a cell, dense scans, only their vertices and centroid); larger ones are filled
    polygon-wise and their edges drawn as lines (vertical faces have a line footprint).
    float32 input is kept float32 (fast for million-triangle scans).
    """
    mask = np.zeros(shape, bool)
    if len(tris) == 0:
        return mask
    tris = np.asarray(tris)
    if tris.dtype not in (np.float32, np.float64):
        tris = tris.astype(np.float64)
    if z_range is not None:
        zmin, zmax = tris[..., 2].min(1), tris[..., 2].max(1)
        tris = tris[(zmax >= z_range[0]) & (zmin <= z_range[1])]
    ext = (tris[..., :2].max(1) - tris[..., :2].min(1)).max(1)
    tiny = ext <= 0.5 * resolution
    small = (ext <= 2 * resolution) & ~tiny
    for sel, with_midpoints in ((tiny, False), (small, True)):
        sm = tris[sel]
        if not len(sm):
            continue
        parts = [sm, sm.mean(1, keepdims=True)]
        if with_midpoints:
            parts.append((sm + sm[:, [1, 2, 0]]) / 2)
        pts = np.concatenate(parts, 1).reshape(-1, 3)
        if z_range is not None:
            pts = pts[(pts[:, 2] >= z_range[0] - resolution) & (pts[:, 2] <= z_range[1])]
        ij = np.rint((pts[:, [1, 0]] - origin[[1, 0]]) / resolution).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
        mask[ij[ok, 0], ij[ok, 1]] = True
    for tri in np.asarray(tris[~(tiny | small)], np.float64):
        poly = tri
        if z_range is not None:
            poly = _clip_polygon_z(_clip_polygon_z(tri, z_range[0], True), z_range[1], False)
            if len(poly) < 2:
                continue
        rc = (poly[:, [1, 0]] - origin[[1, 0]]) / resolution
        rr, cc = draw.polygon(rc[:, 0], rc[:, 1], shape=shape)
        mask[rr, cc] = True
        ri = np.rint(rc).astype(np.int64)
        for k in range(len(ri)):
            r0, c0 = ri[k]
            r1, c1 = ri[(k + 1) % len(ri)]
            lr, lc = draw.line(int(r0), int(c0), int(r1), int(c1))
            ok = (lr >= 0) & (lr < shape[0]) & (lc >= 0) & (lc < shape[1])
            mask[lr[ok], lc[ok]] = True
    return mask


def floor_triangles(tris: np.ndarray, floor_z: float, tolerance: float) -> np.ndarray:
    """Upward-facing triangles (normal z > 0.9) with every vertex within tolerance of floor_z."""
    t = np.asarray(tris)
    if t.dtype not in (np.float32, np.float64):
        t = t.astype(np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    norm = np.linalg.norm(n, axis=1)
    up = (n[:, 2] > 0.9 * norm) & (norm > 0)
    near = np.all(np.abs(t[..., 2] - floor_z) <= tolerance, axis=1)
    return t[up & near]


# ----------------------------------------------------------------------------- distance field


@dataclass(frozen=True, eq=False)
class DistanceField:
    """Geodesic distance (m) to ``goal`` over a grid's free cells; inf where unreachable."""

    grid: WalkableGrid
    goal: np.ndarray
    values: np.ndarray = field(repr=False)
    #: Smooth paths instead of shortcutting them (keeps a clearance-weighted path off the walls).
    keep_clearance: bool = False

    def distance(self, xy: Sequence[float]) -> float:
        """Geodesic distance (m) from world ``xy`` to the goal; inf if unreachable/outside.

        Off-grid-centre points take min over the 4 surrounding reachable cells of
        ``D(cell) + |xy - cell|``; points in blocked cells go through their nearest free cell.
        """
        p = np.asarray(xy, float)[:2]
        g = self.grid
        own = g.world_to_cell(p)
        if g.in_bounds(own) and g.free[own[0], own[1]] and not np.isfinite(self.values[tuple(own)]):
            return float("inf")  # a free cell of another component: no diagonal leaks
        f = (p[[1, 0]] - g.origin[[1, 0]]) / g.resolution
        i0, j0 = np.floor(f).astype(int)
        best = np.inf
        for di in (0, 1):
            for dj in (0, 1):
                i, j = i0 + di, j0 + dj
                if 0 <= i < g.shape[0] and 0 <= j < g.shape[1] and np.isfinite(self.values[i, j]):
                    c = g.cell_to_world((i, j))
                    best = min(best, float(self.values[i, j] + np.hypot(*(p - c))))
        if np.isfinite(best):
            return best
        cell = g.world_to_cell(p)
        if not g.in_bounds(cell):
            return float("inf")
        ni, nj = g.nearest_free_index[:, cell[0], cell[1]]
        if not g.free[ni, nj] or not np.isfinite(self.values[ni, nj]):
            return float("inf")
        c = g.cell_to_world((ni, nj))
        return float(self.values[ni, nj] + np.hypot(*(p - c)))

    def path(self, start_xy: Sequence[float], spacing: float = 0.2) -> np.ndarray:
        """Shortest path (N, 2) world m from start to the goal, points <= ``spacing`` apart.

        Descends the distance field cell by cell (8-neighbourhood), then shortcuts with line of
        sight (:meth:`WalkableGrid.segment_free`) and resamples. Raises
        :class:`UnreachableGoalError` (a ValueError) if the goal cannot be reached.
        """
        g = self.grid
        start = np.asarray(start_xy, float)[:2]
        cell = g.world_to_cell(g.snap(start))
        if not np.isfinite(self.values[cell[0], cell[1]]):
            raise UnreachableGoalError(
                f"goal {self.goal.tolist()} is unreachable from {start.tolist()}"
            )
        cells = [tuple(cell)]
        goal_cell = tuple(g.world_to_cell(self.goal))
        cur = np.array(cell)
        for _ in range(g.free.size):
            if tuple(cur) == goal_cell or self.values[cur[0], cur[1]] <= g.resolution * 0.5:
                break
            nb = cur + _NEIGHBOURS
            ok = (
                (nb[:, 0] >= 0)
                & (nb[:, 0] < g.shape[0])
                & (nb[:, 1] >= 0)
                & (nb[:, 1] < g.shape[1])
            )
            nbc = np.clip(nb, 0, np.array(g.shape) - 1)
            vals = np.where(ok, self.values[nbc[:, 0], nbc[:, 1]], np.inf)
            for k in _DIAGONALS:  # no corner cutting: both orthogonal cells must be reachable
                a, b = _DIAGONAL_SIDES[k]
                if not (np.isfinite(vals[a]) and np.isfinite(vals[b])):
                    vals[k] = np.inf
            k = int(np.argmin(vals))
            if not vals[k] < self.values[cur[0], cur[1]]:
                break
            cur = nb[k]
            cells.append(tuple(int(c) for c in cur))
        pts = [start] if g.is_free(start) else []
        pts += [g.cell_to_world(c) for c in cells]
        pts.append(self.goal)
        poly = _dedupe(np.asarray(pts, float))
        if self.keep_clearance:
            poly = smooth_keeping_free(poly, g)
        else:
            poly = shortcut(poly, g.segment_free)
        return resample_path(poly, spacing, keep_vertices=True)


def _dedupe(poly: np.ndarray, eps: float = 1e-9) -> np.ndarray:
    keep = np.ones(len(poly), bool)
    keep[1:] = np.linalg.norm(np.diff(poly, axis=0), axis=1) > eps
    return poly[keep]


def shortcut(poly: np.ndarray, visible) -> np.ndarray:
    """Greedy line-of-sight simplification: from each kept point jump to the farthest visible."""
    if len(poly) <= 2:
        return poly
    out = [poly[0]]
    i = 0
    while i < len(poly) - 1:
        j = i + 1
        while j + 1 < len(poly) and visible(poly[i], poly[j + 1]):
            j += 1
        out.append(poly[j])
        i = j
    return np.asarray(out)


def smooth_keeping_free(poly: np.ndarray, grid: WalkableGrid, window: int = 9) -> np.ndarray:
    """Moving-average smoothing of a cell-by-cell path (ends fixed), kept only if still free.

    Unlike a line-of-sight shortcut it keeps the path where the field put it (clear of walls)
    and only removes the 8-neighbourhood staircase.
    """
    if len(poly) <= 2 or window < 2:
        return poly
    pad = window // 2
    padded = np.vstack([np.repeat(poly[:1], pad, 0), poly, np.repeat(poly[-1:], pad, 0)])
    kernel = np.ones(window) / window
    smooth = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in (0, 1)], 1)
    smooth[0], smooth[-1] = poly[0], poly[-1]
    if all(grid.segment_free(a, b) for a, b in zip(smooth[:-1], smooth[1:], strict=True)):
        return smooth
    return poly


# ----------------------------------------------------------------------------- grid


@dataclass(frozen=True, eq=False)
class WalkableGrid:
    """Occupancy grid of the robot's free footprint (True = the base centre may be there).

    resolution: m per cell; origin: world xy (m) of cell (0, 0)'s centre; free: bool (H, W),
    already inflated by the robot radius; floor: bool (H, W) raw floor mask (or None).
    """

    resolution: float
    origin: np.ndarray
    free: np.ndarray = field(repr=False)
    floor: np.ndarray | None = field(default=None, repr=False)
    robot_radius: float = 0.25

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) = (rows along y, columns along x)."""
        return tuple(self.free.shape)  # type: ignore[return-value]

    def world_to_cell(self, xy: np.ndarray | Sequence[float]) -> np.ndarray:
        """Cell indices (i, j) (int, (2,) or (N, 2)) of world xy (m); may be out of bounds."""
        p = np.asarray(xy, float)
        return np.rint((p[..., [1, 0]] - self.origin[[1, 0]]) / self.resolution).astype(np.int64)

    def cell_to_world(self, ij: np.ndarray | Sequence[int]) -> np.ndarray:
        """World xy (m) of cell centres (i, j); (2,) or (N, 2)."""
        c = np.asarray(ij, float)
        return self.origin + c[..., [1, 0]] * self.resolution

    def in_bounds(self, ij: np.ndarray) -> np.ndarray | bool:
        """Whether cell indices lie inside the grid."""
        ij = np.asarray(ij)
        return (
            (ij[..., 0] >= 0)
            & (ij[..., 0] < self.shape[0])
            & (ij[..., 1] >= 0)
            & (ij[..., 1] < self.shape[1])
        )

    def is_free(self, xy: np.ndarray | Sequence[float]) -> np.ndarray | bool:
        """Free test of world xy: (2,) -> bool, (N, 2) -> bool array. Out of bounds = False."""
        ij = self.world_to_cell(xy)
        inside = self.in_bounds(ij)
        ijc = np.clip(ij, 0, np.array(self.shape) - 1)
        res = inside & self.free[ijc[..., 0], ijc[..., 1]]
        return bool(res) if np.ndim(res) == 0 else res

    @cached_property
    def nearest_free_index(self) -> np.ndarray:
        """(2, H, W) indices of the nearest free cell of every cell (EDT)."""
        _, idx = ndimage.distance_transform_edt(~self.free, return_indices=True)
        return idx

    def snap(self, xy: Sequence[float], max_distance: float = np.inf) -> np.ndarray:
        """Centre (2,) of the free cell nearest to world xy, or xy itself if it is free.

        Raises :class:`NoWalkableFloorError` if the grid has no free cell, or
        :class:`StartPoseError` if the nearest is farther than ``max_distance`` (both ValueErrors).
        """
        p = np.asarray(xy, float)[:2]
        if not self.free.any():
            raise NoWalkableFloorError("the walkable grid has no free cell")
        if self.is_free(p):
            return p.copy()
        ij = np.clip(self.world_to_cell(p), 0, np.array(self.shape) - 1)
        ni, nj = self.nearest_free_index[:, ij[0], ij[1]]
        c = self.cell_to_world((ni, nj))
        if np.hypot(*(c - p)) > max_distance:
            raise StartPoseError(f"no free cell within {max_distance} m of {p.tolist()}")
        return c

    @cached_property
    def _labels(self) -> np.ndarray:
        """Connected components of the free cells (4-connected, as the fast marching moves)."""
        labels, _ = ndimage.label(self.free)
        return labels

    def component_at(self, xy: Sequence[float]) -> int:
        """Label (>= 1) of the connected free component holding world xy; 0 if xy is not free."""
        if not self.is_free(xy):
            return 0
        i, j = self.world_to_cell(np.asarray(xy, float)[:2])
        return int(self._labels[i, j])

    def reachable_from(self, start_xy: Sequence[float]) -> np.ndarray:
        """Bool (H, W) mask of the free cells the robot can reach from world ``start_xy``.

        All False when the start is not on a free cell. Free cells outside the mask (inside a
        closed box, a pocket behind furniture, another storey's stair well) are never goals.
        """
        label = self.component_at(start_xy)
        if label == 0:
            return np.zeros(self.shape, bool)
        return self._labels == label

    def snap_reachable(
        self, start_xy: Sequence[float], xy: Sequence[float], max_distance: float = np.inf
    ) -> np.ndarray | None:
        """Centre (2,) of the cell reachable from ``start_xy`` nearest to world xy (xy itself
        when it is reachable); None if none is within ``max_distance`` m or the start is not free.
        """
        p = np.asarray(xy, float)[:2]
        label = self.component_at(start_xy)
        if label != 0 and self.component_at(p) == label:
            return p.copy()
        mask = self.reachable_from(start_xy)
        if not mask.any():
            return None
        cells = np.argwhere(mask)
        d = np.hypot(*(self.cell_to_world(cells) - p).T)
        k = int(np.argmin(d))
        return self.cell_to_world(cells[k]) if d[k] <= max_distance else None

    @cached_property
    def largest_component(self) -> np.ndarray:
        """Bool (H, W) mask of the largest connected free component (all False if none)."""
        labels = self._labels
        if labels.max() == 0:
            return np.zeros(self.shape, bool)
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        return labels == int(np.argmax(sizes))

    @cached_property
    def _field_cache(self) -> dict:
        return {}

    @cached_property
    def clearance(self) -> np.ndarray:
        """(H, W) distance (m) from each free cell centre to the nearest non-free cell."""
        return ndimage.distance_transform_edt(self.free) * self.resolution

    def distance_field(self, goal_xy: Sequence[float], clearance: float = 0.0) -> DistanceField:
        """Geodesic distance field to ``goal_xy`` (snapped to the nearest free cell if needed).

        With ``clearance`` > 0 the field is a travel time (s at 1 m/s) whose speed falls
        quadratically from 1 to 0.1 as a cell's :attr:`clearance` drops below ``clearance``
        metres, so paths descending it run clear of the walls they follow and of the convex
        corners they turn around where there is room, and pass narrow doors in the middle; they
        are smoothed rather than shortcut, so they stay where the field put them.
        """
        goal = self.snap(goal_xy)
        gij = tuple(self.world_to_cell(goal))
        key = (gij, tuple(np.round(goal, 6)), float(clearance))
        cache = self._field_cache
        if key in cache:
            return cache[key]
        comp = self._labels == self._labels[gij]
        H, W = self.shape
        yy, xx = np.mgrid[0:H, 0:W]
        cx = self.origin[0] + xx * self.resolution
        cy = self.origin[1] + yy * self.resolution
        r0 = 1.5 * self.resolution
        eucl = np.hypot(cx - goal[0], cy - goal[1])
        phi = np.ma.MaskedArray(eucl - r0, mask=~comp)
        if np.all(phi[comp] > 0):  # make sure the zero level set exists
            phi[gij] = -r0
        if clearance > 0:
            speed = 0.1 + 0.9 * np.clip(self.clearance / clearance, 0.0, 1.0) ** 2
            d = skfmm.travel_time(
                phi, np.ma.MaskedArray(speed, mask=~comp), dx=self.resolution, order=1
            )
        else:
            d = skfmm.distance(phi, dx=self.resolution, order=2)
        vals = np.where(comp, np.ma.filled(d, np.inf) + r0, np.inf)
        near = comp & (eucl <= r0)
        vals[near] = eucl[near]
        field_ = DistanceField(self, goal, vals, keep_clearance=clearance > 0)
        if len(cache) > 16:
            cache.pop(next(iter(cache)))
        cache[key] = field_
        return field_

    def safe_path(
        self,
        a_xy: Sequence[float],
        b_xy: Sequence[float],
        clearance: float = 0.3,
        spacing: float = 0.2,
    ) -> np.ndarray:
        """A free path (N, 2) from a to b that stays up to ``clearance`` m clear of walls.

        Not the shortest: it trades a little length for distance to the walls it runs along
        (see :meth:`distance_field`). ``clearance = 0`` gives :meth:`shortest_path`.
        """
        return self.distance_field(b_xy, clearance).path(a_xy, spacing)

    def reachable(self, a_xy: Sequence[float], b_xy: Sequence[float]) -> bool:
        """True if ``b`` can be walked to from ``a``: both snapped to their nearest free cell lie
        in one connected free component (4-connected, as the fast marching and the paths, which
        never cut a corner, move; see :meth:`reachable_from`)."""
        ia = tuple(self.world_to_cell(self.snap(a_xy)))
        ib = tuple(self.world_to_cell(self.snap(b_xy)))
        return bool(self._labels[ia] == self._labels[ib])

    def geodesic_distance(self, a_xy: Sequence[float], b_xy: Sequence[float]) -> float:
        """Geodesic distance (m) from a to b over free cells; inf if unreachable.

        Both points are snapped to their nearest free cell; inf when those cells lie in
        different connected components (:meth:`reachable_from`).
        """
        return self.distance_field(b_xy).distance(a_xy)

    def shortest_path(
        self, a_xy: Sequence[float], b_xy: Sequence[float], spacing: float = 0.2
    ) -> np.ndarray:
        """Shortest free path (N, 2) world m from a to b (see :meth:`DistanceField.path`)."""
        return self.distance_field(b_xy).path(a_xy, spacing)

    def segment_free(self, a_xy: Sequence[float], b_xy: Sequence[float]) -> bool:
        """True if every cell along the straight segment a -> b (world m) is free."""
        a = np.asarray(a_xy, float)[:2]
        b = np.asarray(b_xy, float)[:2]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / (0.25 * self.resolution))) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.is_free(a + t * (b - a))))

    def save(self, path) -> None:
        """Write the grid (arrays and parameters) as an ``.npz`` file (see :meth:`load`)."""
        floor = self.floor if self.floor is not None else np.zeros((0, 0), bool)
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                free=self.free,
                floor=floor,
                origin=self.origin,
                resolution=self.resolution,
                robot_radius=self.robot_radius,
            )

    @classmethod
    def load(cls, path) -> WalkableGrid:
        """Read a grid written by :meth:`save` (raises OSError / SceneError, a ValueError / KeyError
        if bad)."""
        with np.load(path) as d:
            free = np.asarray(d["free"], bool)
            floor = np.asarray(d["floor"], bool)
            if free.ndim != 2 or (floor.size and floor.shape != free.shape):
                raise SceneError(f"{path}: inconsistent walkable grid arrays")
            return cls(
                resolution=float(d["resolution"]),
                origin=np.asarray(d["origin"], float).reshape(2),
                free=free,
                floor=floor if floor.size else None,
                robot_radius=float(d["robot_radius"]),
            )

    def to_image(self) -> np.ndarray:
        """Top-down uint8 (H, W, 3) map, north (+y) up: free light, floor grey, blocked dark."""
        img = np.full(self.shape + (3,), 40, np.uint8)
        if self.floor is not None:
            img[self.floor] = (150, 150, 150)
        img[self.free] = (235, 235, 235)
        return img[::-1].copy()

    def world_to_pixel(self, xy: np.ndarray | Sequence[float]) -> np.ndarray:
        """(u, v) pixel coordinates (column, row; float) of world xy in :meth:`to_image`."""
        p = np.asarray(xy, float)
        u = (p[..., 0] - self.origin[0]) / self.resolution
        v = (self.shape[0] - 1) - (p[..., 1] - self.origin[1]) / self.resolution
        return np.stack([u, v], -1)


def build_walkable(
    triangles: np.ndarray,
    floor_z: float,
    params: WalkableParams | None = None,
    source: str = "scene",
) -> WalkableGrid:
    """Build the walkable grid from world triangles (F, 3, 3) (z up, m) with floor at floor_z.

    Raises NoWalkableFloorError if there is no upward-facing floor or no free cell.
    """
    p = params or WalkableParams()
    tris = np.asarray(triangles)
    if tris.dtype not in (np.float32, np.float64):
        tris = tris.astype(np.float64)
    res = p.resolution
    ftris = floor_triangles(tris, floor_z, p.floor_tolerance)
    if len(ftris) == 0:
        raise NoWalkableFloorError(
            f"{source}: no upward-facing floor triangles within {p.floor_tolerance} m of floor "
            f"z = {floor_z:.3f}; check the up axis (override the detected one with "
            "--up-axis=AXIS or up_axis in scene.toml [mesh]), set floor_to_zero or add a floor"
        )
    lo = ftris[..., :2].reshape(-1, 2).min(0).astype(np.float64) - 3 * res
    hi = ftris[..., :2].reshape(-1, 2).max(0).astype(np.float64) + 3 * res
    shape = (int(np.ceil((hi[1] - lo[1]) / res)) + 1, int(np.ceil((hi[0] - lo[0]) / res)) + 1)
    origin = lo
    floor = rasterize_triangles(ftris, shape, origin, res)
    if p.close_holes > 0:
        k = max(1, int(round(p.close_holes / res)))
        floor = ndimage.binary_closing(floor, structure=np.ones((2 * k + 1, 2 * k + 1)))
    band = (floor_z + p.height_band[0], floor_z + p.height_band[1])
    blocked = rasterize_triangles(tris, shape, origin, res, z_range=band)
    ok = floor & ~blocked
    clearance = ndimage.distance_transform_edt(ok) * res
    free = clearance > p.robot_radius
    if not free.any():
        raise NoWalkableFloorError(
            f"{source}: no floor cell has {p.robot_radius} m clearance from obstacles in the "
            f"height band {p.height_band} m; lower robot_radius or check the scene scale"
        )
    return WalkableGrid(
        resolution=res, origin=origin, free=free, floor=floor, robot_radius=p.robot_radius
    )
