"""The simulation-only safety net, on or off (``--guard on|off``), and contact without it.

With the guard **on** (the default) the simulated plants keep the robot out of obstacles before
they are touched: the kinematic and response plants refuse (or slide) any move that leaves the
walkable grid (free floor inflated by the robot radius), the physics plant drops the part of a
command that would leave it. A real G1 has no such net.

With the guard **off** nothing stops the robot before contact:

- kinematic and response plants: a **contact** is the robot's footprint (a disc of the grid's
  ``robot_radius`` around the base) overlapping an UNINFLATED blocked cell (the scene's geometry in
  the robot's height band, :meth:`~traj_vln_mj.scene.Scene.obstacle_cells`), or the
  base leaving the floor; the robot stops at the last contact-free point of the move, as at a
  bump, with no sliding (:class:`ContactFootprint`);
- physics plant: the body collides with the obstacle boxes for real and may trip and fall.

Each contact (its onset: a control period in contact after one without) is an event with its
time (:class:`ContactLog`; ``contact_times`` in ``episode.json``, events in ``episode.rrd``).

Frames: world xy, metres; grid cells as :class:`~traj_vln_mj.scene.walkable.WalkableGrid`.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import NamedTuple

import numpy as np

from traj_vln_mj.errors import ConfigError


class Guard(StrEnum):
    """Whether the simulation keeps the robot out of obstacles before contact (``--guard``)."""

    ON = "on"
    OFF = "off"


def parse_guard(value: Guard | str | bool) -> Guard:
    """``"on"``/``"off"`` (or a bool) -> :class:`Guard`; one-line ConfigError otherwise."""
    if isinstance(value, bool):
        return Guard.ON if value else Guard.OFF
    try:
        return Guard(str(getattr(value, "value", value)).lower())
    except ValueError:
        valid = ", ".join(g.value for g in Guard)
        raise ConfigError(f"guard {value!r} is not one of {valid}") from None


class ContactLog:
    """Onset times (simulated s) of contacts: a period in contact after one without."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self._touching = False

    def reset(self) -> None:
        """No contact, no event."""
        self.times = []
        self._touching = False

    def update(self, touching: bool, time: float) -> bool:
        """Record one control period (``touching`` at its end ``time``); True on an onset."""
        onset = touching and not self._touching
        self._touching = touching
        if onset:
            self.times.append(float(time))
        return onset


class ContactMove(NamedTuple):
    """Where a move ended (world xy, m) and whether it ended in contact."""

    xy: np.ndarray
    contact: bool


class ContactFootprint:
    """The robot's footprint disc against the uninflated obstacle cells of a grid.

    ``blocked``: bool (H, W) obstacle cells (rows along +y, columns along +x, cell (i, j) centred
    at ``origin + (j, i) * resolution``); ``floor``: bool (H, W) floor mask or None (all floor);
    ``radius``: the footprint radius (m).
    """

    def __init__(
        self,
        blocked: np.ndarray,
        *,
        origin: np.ndarray,
        resolution: float,
        radius: float,
        floor: np.ndarray | None = None,
    ) -> None:
        if not (math.isfinite(radius) and radius > 0):
            raise ConfigError(f"footprint radius must be a finite number > 0 m, got {radius}")
        self.blocked = np.asarray(blocked, dtype=bool)
        self.floor = None if floor is None else np.asarray(floor, dtype=bool)
        self.origin = np.asarray(origin, dtype=np.float64)
        self.resolution = float(resolution)
        self.radius = float(radius)
        self._reach = int(math.ceil(self.radius / self.resolution)) + 1

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        j, i = np.rint((np.asarray(xy, float) - self.origin) / self.resolution).astype(int)
        return int(i), int(j)

    def overlaps(self, xy: np.ndarray) -> bool:
        """Whether the disc at world ``xy`` overlaps a blocked cell's square (or the base centre
        is off the floor or off the grid)."""
        h, w = self.blocked.shape
        i, j = self._cell(xy)
        if not (0 <= i < h and 0 <= j < w):
            return True
        if self.floor is not None and not self.floor[i, j]:
            return True
        k = self._reach
        i0, i1, j0, j1 = max(0, i - k), min(h, i + k + 1), max(0, j - k), min(w, j + k + 1)
        ii, jj = np.nonzero(self.blocked[i0:i1, j0:j1])
        if ii.size == 0:
            return False
        half = 0.5 * self.resolution
        cx = self.origin[0] + (jj + j0) * self.resolution
        cy = self.origin[1] + (ii + i0) * self.resolution
        dx = np.maximum(np.abs(xy[0] - cx) - half, 0.0)  # distance to each cell's square
        dy = np.maximum(np.abs(xy[1] - cy) - half, 0.0)
        return bool(np.any(dx * dx + dy * dy < self.radius * self.radius))

    def move(self, start: np.ndarray, end: np.ndarray) -> ContactMove:
        """The straight move ``start`` -> ``end`` in sub-steps of at most a quarter cell, stopped
        at the last sub-step that does not touch (no sliding). A disc already touching may move
        only where it touches no more (backing off)."""
        start = np.asarray(start, dtype=np.float64)
        delta = np.asarray(end, dtype=np.float64) - start
        length = float(np.linalg.norm(delta))
        if length < 1e-12:
            return ContactMove(start.copy(), self.overlaps(start))
        n = max(1, math.ceil(length / (0.25 * self.resolution)))
        pos = start.copy()
        for k in range(1, n + 1):
            nxt = start + delta * (k / n)
            if self.overlaps(nxt):
                return ContactMove(pos, True)
            pos = nxt
        return ContactMove(pos, False)


def scene_footprint(scene) -> ContactFootprint:
    """The :class:`ContactFootprint` of ``scene`` (its walkable grid's resolution, origin, floor
    mask and robot radius; the blocked cells before inflation)."""
    grid = scene.walkable
    blocked, _band = scene.obstacle_cells()
    return ContactFootprint(
        blocked,
        origin=grid.origin,
        resolution=grid.resolution,
        radius=grid.robot_radius,
        floor=grid.floor,
    )


__all__ = [
    "ContactFootprint",
    "ContactLog",
    "ContactMove",
    "Guard",
    "parse_guard",
    "scene_footprint",
]
