"""A small closed loop for controller tests: a controller against a plant, no episode loop.

It does what the loop does around a :class:`~traj_vln_mj.control.controller.Controller`: one
command per period, :meth:`sent` after each, and, when the controller says done, zero twists
until the odometry stands (the settle rule) and another :meth:`step` (at most ``rounds``).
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
    max_steps: int = 600,
    rounds: int = 5,
    settle: SettleRule | None = None,
) -> Run:
    """Run ``request`` to its end through ``plant`` (see the module doc)."""
    rule = settle or SettleRule()
    run = Run()
    pose = odometry(plant)
    run.odometry.append((plant.time, *map(float, pose)))
    if isinstance(request, Plan):
        controller.set_plan(request)
    else:
        controller.request_turn(request)
    dt = controller.dt
    steps = 0
    for _ in range(rounds):
        while steps < max_steps:
            twist = controller.step(ControlInput(plant.time, odometry(plant), None))
            if twist is None:
                break
            _send(controller, plant, twist, dt, run)
            steps += 1
        else:
            return run
        waited = 0.0
        while not rule.settled(run.odometry[-200:]) and waited < rule.max_wait_s - 1e-9:
            _send(controller, plant, Twist(), dt, run)
            waited += dt
        if controller.step(ControlInput(plant.time, odometry(plant), None)) is None:
            return run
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
