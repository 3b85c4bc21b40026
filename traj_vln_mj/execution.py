"""The loop's execution: it drives a Controller through the plant, one command per period.

What the loop owns on the real robot (``control/controller.py``): it sends one twist every control
period ``dt`` and reports it to the controller (:meth:`Execution.apply`), runs the stall detector
(a commanded robot that does not move is stopped and its request dropped) and the settle rule
(:meth:`Execution.settle`: zero twists until the odometry stands, at most
``SettleRule.max_wait_s``). :meth:`Execution.run_request` runs one request until the controller
says it is done: every period it passes the settle rule's verdict (``ControlInput.settled``: the
robot stands, or it has held still for ``max_wait_s``) and sends the controller's twist; a moving
command the plant refuses ends the request (dropped, then a settle), and so does a request longer
than ``MAX_ROUNDS * max_steps`` periods. While a planner call is pending
(:meth:`Execution.elapse`), sync planning lets the last command lapse (the plant coasts, the
controller is told nothing went out), async planning keeps following the current plan. Time is the
plant's clock (s).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from traj_vln_mj.control.base import CoastingPlant, Plant, PlantStep
from traj_vln_mj.control.controller import ControlInput, Controller, Plan
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.settle import SettleRule
from traj_vln_mj.control.stall import StallConfig, StallDetector
from traj_vln_mj.episode_log import EpisodeLog
from traj_vln_mj.interrupts import checkpoint

#: A request is cut off after ``MAX_ROUNDS * max_steps`` control periods (a controller that
#: never finishes).
MAX_ROUNDS = 32
#: Odometry rows the settle rule looks back over (more than its hold at 10 Hz).
_SETTLE_ROWS = 200


def stand_plan(odom_pose: np.ndarray) -> Plan:
    """The empty plan: stand where the robot is (drops the current request)."""
    none = np.zeros((0, 2))
    return Plan(odom_waypoints=none, base_waypoints=none, capture_odom_pose=odom_pose)


class Execution:
    """Sends the controller's twists through the plant (see the module doc).

    ``max_steps``: twists in a row a request may send before the loop cuts it off (the
    controller normally finishes first); ``asynchronous``: follow the current plan while a call
    is pending.
    """

    def __init__(
        self,
        plant: Plant,
        controller: Controller,
        log: EpisodeLog,
        *,
        settle: SettleRule,
        max_steps: int,
        asynchronous: bool,
    ) -> None:
        self.plant = plant
        self.controller = controller
        self.log = log
        self.rule = settle
        self.max_steps = max_steps
        self.asynchronous = asynchronous
        self.dt = float(controller.dt)
        self.stall = StallDetector(StallConfig.from_profile())  # control/stall.py (issue 25)
        self.coast: Callable[[float], PlantStep]
        if isinstance(plant, CoastingPlant):
            self.coast = plant.coast
        else:  # a plant without command lapse: a zero twist is the nearest behaviour
            self.coast = lambda dt: plant.apply(Twist(), dt)
        self._waited_until: float | None = None

    def control_input(self, settled: bool = False) -> ControlInput:
        """What the controller sees now."""
        plant = self.plant
        return ControlInput(
            t_s=float(plant.time),
            odom_pose=plant.odometry(),
            body=plant.body_state(),
            settled=settled,
            contacts=len(self.log.collision_times),
        )

    def apply(self, twist: Twist, dt: float | None = None) -> bool:
        """One control period; False when the plant refused the whole move (blocked), the stall
        detector stopped the robot or the robot fell."""
        checkpoint()  # a safe point between control periods (and the renders between them)
        t0 = time.perf_counter()
        plant = self.plant
        before = plant.odometry()
        self.log.sent(twist)
        dt = self.dt if dt is None else dt
        step = plant.apply(twist, dt)
        self.controller.sent(twist, dt)
        self.log.clock.add("control", time.perf_counter() - t0)
        if not self.log.after_step(step):
            return False
        if self.stall.observe(float(plant.time), twist, step.pose2d):
            plant.stop()  # commanded, not moving: stop it and end the call
            return False
        moved = np.linalg.norm(step.pose2d[:2] - before[:2]) > 1e-6 or abs(twist.wz) > 0
        return not (step.collided and not moved)

    def _settled(self, waited: float) -> bool:
        """The settle rule's verdict now (also: the wait is over, or one just ended)."""
        if self._waited_until == self.plant.time:
            return True  # a wait just ended and nothing happened since
        rule = self.rule
        return rule.settled(self.log.odometry[-_SETTLE_ROWS:]) or waited >= rule.max_wait_s - 1e-9

    def settle(self) -> None:
        """Send zero twists until the odometry says the robot stands (or ``max_wait_s``)."""
        waited = 0.0
        while not self.log.fell and not self._settled(waited):
            self.apply(Twist())
            waited += self.dt
        self._waited_until = self.plant.time

    def run_request(self) -> None:
        """Run the controller's current request until it is done (see the module doc)."""
        waited, periods = 0.0, 0
        while not self.log.fell:
            settled = self._settled(waited)
            if settled:
                self._waited_until = self.plant.time
            twist = self.controller.step(self.control_input(settled))
            if twist is None:
                return
            periods += 1
            if periods > MAX_ROUNDS * self.max_steps:
                break
            ok = self.apply(twist)
            if twist == Twist():  # holding still: the settle wait goes on
                waited += self.dt
                continue
            if not ok:
                break
            waited = 0.0
        self.controller.set_plan(stand_plan(self.plant.odometry()))  # cut off: drop it
        self.settle()

    def elapse(self, seconds: float) -> None:
        """Let ``seconds`` pass while a call is pending (see the module doc)."""
        left = float(seconds)
        while left > 1e-9 and not self.log.fell:
            h = min(self.dt, left)
            self.pending_step(h)
            left -= h

    def pending_step(self, h: float) -> None:
        """One control period of ``h`` s while a call is pending."""
        if self.asynchronous:
            twist = self.controller.step(self.control_input()) or Twist()
            if not self.apply(twist, h):
                self.controller.set_plan(stand_plan(self.plant.odometry()))  # blocked: drop it
            return
        checkpoint()  # a safe point in the coast while a call is pending
        t0 = time.perf_counter()
        step = self.coast(h)
        self.controller.sent(None, h)
        self.log.clock.add("control", time.perf_counter() - t0)
        self.log.after_step(step)
