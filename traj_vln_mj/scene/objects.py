"""Semantic annotations of a scene: labelled objects and rooms (world z up, metres)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class SemanticObject:
    """A labelled object: world AABB centre ``position`` (3,) m, full ``extent`` (3,) m, room,
    and ``color``: sRGB 0-255 of its main material, or None when unknown."""

    label: str
    position: np.ndarray
    extent: np.ndarray
    room: str | None = None
    color: tuple[int, int, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", np.asarray(self.position, float).reshape(3))
        object.__setattr__(self, "extent", np.asarray(self.extent, float).reshape(3))


@dataclass(frozen=True)
class Room:
    """An axis-aligned room footprint: world xy corners (m)."""

    name: str
    min_xy: tuple[float, float]
    max_xy: tuple[float, float]

    def contains(self, xy: np.ndarray | Sequence[float]) -> bool:
        """Whether world xy (m) lies inside the footprint (edges included)."""
        return bool(
            self.min_xy[0] <= xy[0] <= self.max_xy[0] and self.min_xy[1] <= xy[1] <= self.max_xy[1]
        )
