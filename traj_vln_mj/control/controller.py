"""What the episode loop (and ``deploy``) needs from control logic: the Controller protocol.

A team's own controller implements this protocol and runs through ``--controller NAME`` or
``--controller module:Class`` (see ``control/registry.py`` and docs/controllers.md). The loop owns
what it owns on the real robot: it sends one command every control period, runs the stall
detector and the settle rule (``control/settle.py``); the controller owns the rest.

One request at a time: a waypoint :class:`Plan` (a new one replaces the current) or a
:class:`TurnRequest` (turn in place). Per control period the loop calls :meth:`Controller.step`
with a :class:`ControlInput` and sends the returned twist (a zero twist: hold still); ``None``
means the request is done. ``ControlInput.settled`` carries the loop's settle-rule verdict (the
robot stands, or it has held still for ``SettleRule.max_wait_s``), so a controller that corrects
a turn or stop only once the robot stands holds still (zero twists) until it is true, then
corrects (twists again) or finishes (``None``). The loop bounds a request's length, drops a
request whose moving command the plant refused (blocked, stalled), settles after a plan (before
it measures the stop) and before every capture in sync planning. A :class:`Plan` without
waypoints means: stand (the current request is dropped). After every period the loop reports
what really went out with :meth:`Controller.sent` (``None``: nothing was sent, the last command
lapses, for example while a planner call is pending in sync mode), so a controller that models
the robot's latency and coast stays in step with the command stream. The loop does not wait
after a turn: a controller that wants its turn measured at rest holds still until ``settled``.

Frames and units: odometry frame poses ``(x, y, yaw)`` in metres and radians; ``base`` is the
robot's base frame at capture (x forward, y left); twists in the base frame now (m/s, rad/s).
Controllers that model the robot read a BELIEVED response profile (by default
``assets/g1/response.toml``, or a ``[profile]`` table in the controller's config), never the
simulated plant's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.robot.body_state import BodyState


@dataclass(frozen=True, kw_only=True)
class Plan:
    """A new waypoint plan, from one stage-2 answer (or a pixel-goal path).

    ``odom_waypoints`` (N, 2): the waypoints in the odometry frame, placed by the loop with the
    capture-time odometry pose ``capture_odom_pose`` (x, y, yaw); ``base_waypoints`` (N, 2): the
    same waypoints as deprojected, in the base frame at capture time. ``stop_at_end``: the robot
    is to come to rest on the last waypoint (sync planning; in async planning a newer plan may
    replace this one before it ends).
    """

    odom_waypoints: np.ndarray
    base_waypoints: np.ndarray
    capture_odom_pose: np.ndarray
    stop_at_end: bool = True


@dataclass(frozen=True, kw_only=True)
class TurnRequest:
    """Turn in place by ``angle_rad`` (counter-clockwise positive) from the capture-time odometry
    yaw ``from_yaw_rad``: the target is the odometry yaw ``from_yaw_rad + angle_rad``."""

    angle_rad: float
    from_yaw_rad: float

    @property
    def target_yaw_rad(self) -> float:
        """The odometry-frame yaw to come to rest at (radians, not wrapped)."""
        return self.from_yaw_rad + self.angle_rad


class ControlInput(NamedTuple):
    """What the controller sees each period: the time ``t_s`` (the plant's clock, s), the
    odometry pose ``odom_pose`` (x, y, yaw) and the estimator's body state (None when the plant
    reports none).

    ``settled``: the loop's settle rule says the robot stands now (or it has held still for the
    rule's ``max_wait_s``): the loop owns that rule, and a controller that corrects a stop or
    turn only once the robot stands reads the verdict here. ``contacts``: how many control
    periods so far ended with the body in contact (simulation; 0 where the plant reports none),
    so a controller can stop correcting once the body touches something.
    """

    t_s: float
    odom_pose: np.ndarray
    body: BodyState | None
    settled: bool = False
    contacts: int = 0


@runtime_checkable
class Controller(Protocol):
    """Control logic the loop drives (see the module doc)."""

    #: Control period (s): the loop sends one command every ``dt`` seconds.
    dt: float

    def reset(self) -> None:
        """Forget any request and any model state: the robot stands, nothing was sent."""
        ...

    def set_plan(self, plan: Plan) -> None:
        """Follow ``plan`` from now on (replaces the current request)."""
        ...

    def request_turn(self, turn: TurnRequest) -> None:
        """Turn in place as ``turn`` says (replaces the current request)."""
        ...

    def step(self, state: ControlInput) -> Twist | None:
        """One control period: the twist to send (zero: hold still), or None when the request
        is done."""
        ...

    def sent(self, twist: Twist | None, dt: float) -> None:
        """What went out in the last ``dt`` seconds (None: nothing, the last command lapses)."""
        ...
