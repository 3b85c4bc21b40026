"""When the robot counts as standing still: the one settle rule of the loop.

Settled: the robot's odometry moved slower than ``speed`` (m/s) and turned slower than
``yaw_rate`` (rad/s) over every control period of the last ``hold_s`` seconds. A wait for it
(:meth:`SettleRule.max_wait_s`) gives up after ``max_wait_s`` (the robot may sway in place). The
sync planning mode waits for it before every capture; turns and waypoint stops are recorded
settled, a turn once its heading is also steady (:func:`heading_steady`). Odometry
samples are rows ``(t, x, y, yaw)``, seconds, metres, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class SettleRule:
    """Standing still: below ``speed`` m/s and ``yaw_rate`` rad/s for ``hold_s`` s; a wait for
    it lasts at most ``max_wait_s`` s."""

    speed: float = 0.02
    yaw_rate: float = 0.02
    hold_s: float = 0.5
    max_wait_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("speed", "yaw_rate", "hold_s", "max_wait_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"settle {name} must be a finite number >= 0, got {value}")

    def settled(self, odometry: list | np.ndarray) -> bool:
        """Whether the last ``hold_s`` seconds of odometry rows ``(t, x, y, yaw)`` stood still."""
        rows = np.asarray(odometry, dtype=np.float64).reshape(-1, 4)
        if len(rows) == 0:
            return False
        t_end = rows[-1, 0]
        if t_end - rows[0, 0] < self.hold_s - 1e-9:
            # the episode is younger than the hold: only the start's standing robot has been seen
            window = rows
            if len(rows) < 2:
                return True
        else:
            first = int(np.searchsorted(rows[:, 0], t_end - self.hold_s - 1e-9, side="left"))
            window = rows[min(first, len(rows) - 2) :]
        dt = np.diff(window[:, 0])
        ok = dt > 1e-9
        if not ok.any():
            return True
        step = np.hypot(np.diff(window[:, 1]), np.diff(window[:, 2]))[ok] / dt[ok]
        dyaw = np.abs(np.angle(np.exp(1j * np.diff(window[:, 3]))))[ok] / dt[ok]
        return bool(np.all(step < self.speed) and np.all(dyaw < self.yaw_rate))


def heading_steady(odometry: list | np.ndarray, *, within: float, hold_s: float) -> bool:
    """Whether the odometry yaw of rows ``(t, x, y, yaw)`` stayed within ``within`` (rad) of its
    last value over the last ``hold_s`` seconds. A turn is judged on a steady heading: a
    standing G1 keeps settling over its feet for a second or two, slower than the settle rule's
    ``yaw_rate``."""
    rows = np.asarray(odometry, dtype=np.float64).reshape(-1, 4)
    if len(rows) == 0:
        return False
    window = rows[rows[:, 0] >= rows[-1, 0] - hold_s - 1e-9]
    off = np.abs(np.angle(np.exp(1j * (window[:, 3] - rows[-1, 3]))))
    return bool(np.max(off) <= within)


__all__ = ["SettleRule", "heading_steady"]
