"""A small closed loop for controller tests: a controller against a plant, no episode loop.

It does what the loop (``execution.py``) does around a
:class:`~traj_vln_mj.control.controller.Controller`: one command per period, :meth:`sent` after
each, the settle rule's verdict in ``ControlInput.settled``, and a settle after a plan.
"""

from __future__ import annotations

import numpy as np

from traj_vln_mj.control.controller import ControlInput, Controller, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import FreeFloorBase, ResponsePlant, ResponseProfile
from traj_vln_mj.control.settle import SettleRule


class Run:
    """What a driven request did: the odometry rows (t, x, y, yaw) and the twists sent."""

    def __init__(self) -> None:
        self.odometry: list[tuple[float, float, float, float]] = []
        self.twists: list[Twist] = []

    @property
    def final(self) -> np.ndarray:
        """The last odometry pose (x, y, yaw)."""
        return np.asarray(self.odometry[-1][1:])

    def path(self) -> np.ndarray:
        """(N, 2) odometry positions."""
        return np.asarray(self.odometry)[:, 1:3]


def make_plant(profile: ResponseProfile | None) -> FreeFloorBase | ResponsePlant:
    """The exact free-floor base (``None``) or the response plant of ``profile`` on it."""
    return FreeFloorBase() if profile is None else ResponsePlant(FreeFloorBase(), profile)


def odometry(plant: FreeFloorBase | ResponsePlant) -> np.ndarray:
    """The plant's odometry (the free base's pose is exact)."""
    if isinstance(plant, ResponsePlant):
        return plant.odometry()
    return plant.true_pose2d()


def drive(
    controller: Controller,
    plant: FreeFloorBase | ResponsePlant,
    request: Plan | TurnRequest,
    *,
    max_steps: int = 1200,
    settle: SettleRule | None = None,
) -> Run:
    """Run ``request`` until the controller says done, as the loop's ``run_request`` does: each
    period the settle rule's verdict goes in ``ControlInput.settled`` (a zero twist is holding
    still, the wait goes on); after a plan the robot settles."""
    rule = settle or SettleRule()
    run = Run()
    run.odometry.append((plant.time, *map(float, odometry(plant))))
    if isinstance(request, Plan):
        controller.set_plan(request)
    else:
        controller.request_turn(request)
    waited = 0.0
    for _ in range(max_steps):
        settled = rule.settled(run.odometry[-200:]) or waited >= rule.max_wait_s - 1e-9
        twist = controller.step(ControlInput(plant.time, odometry(plant), None, settled=settled))
        if twist is None:
            break
        _send(controller, plant, twist, controller.dt, run)
        waited = waited + controller.dt if twist == Twist() else 0.0
    if isinstance(request, Plan):
        waited = 0.0
        while not rule.settled(run.odometry[-200:]) and waited < rule.max_wait_s - 1e-9:
            _send(controller, plant, Twist(), controller.dt, run)
            waited += controller.dt
    return run


def _send(
    controller: Controller,
    plant: FreeFloorBase | ResponsePlant,
    twist: Twist,
    dt: float,
    run: Run,
) -> None:
    plant.apply(twist, dt)
    controller.sent(twist, dt)
    run.twists.append(twist)
    run.odometry.append((plant.time, *map(float, odometry(plant))))


def straight_plan(length: float, n: int = 1, yaw: float = 0.0) -> Plan:
    """Waypoints along the heading ``yaw`` from the origin, the last ``length`` m away."""
    s = np.linspace(length / n, length, n)
    pts = np.column_stack([s * np.cos(yaw), s * np.sin(yaw)])
    return Plan(odom_waypoints=pts, base_waypoints=pts, capture_odom_pose=np.zeros(3))
