"""Controllers for the tests (``--controller tests.controllers_support:NAME``).

``StandController`` never moves (registry tests); the seeded faulty controllers below each have
one fault the fault suite is meant to catch (tests/test_faults_suite.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from traj_vln_mj.control.controller import ControlInput, Plan, TurnRequest
from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.follower_controller import FollowerController
from traj_vln_mj.control.response import ResponseProfile


@dataclass(frozen=True, kw_only=True)
class StandConfig:
    """Settings of the test controller."""

    dt: float = 0.1
    label: str = "x"
    hold: bool = False


class StandController:
    """A Controller that never moves (for the registry tests)."""

    Config = StandConfig

    def __init__(self, config: StandConfig, *, profile: ResponseProfile | None = None) -> None:
        self.config, self.profile, self.dt = config, profile, config.dt

    def reset(self) -> None: ...

    def set_plan(self, plan: object) -> None: ...

    def request_turn(self, turn: object) -> None: ...

    def step(self, state: object) -> None:
        return None

    def sent(self, twist: object, dt: float) -> None: ...


# -- seeded faulty controllers: each fails the fault-suite scenario meant to catch it ----------


class TurnsOpenLoop(FollowerController):
    """Turns on the believed latency and coast alone: never corrects a turn once the robot
    stands, so a robot whose latency differs from the belief ends off target (caught by
    ``latency-split``). (Ignoring the latency outright fails ``nominal`` already: a 30 deg turn
    settled 7.2 deg off on the shipped profile.)"""

    def request_turn(self, turn: TurnRequest) -> None:
        super().request_turn(turn)
        self._corrections = self.config.max_corrections  # none left: the settled yaw stands


class DeadBandNearWaypoints(FollowerController):
    """Within 0.4 m of the last waypoint commands 0.195 m/s: above the believed dead band
    (0.19 m/s), inside the robot's at the range's high end (caught by ``deadband-high``)."""

    def step(self, state: ControlInput) -> Twist | None:
        twist = super().step(state)
        targets = self._targets
        if twist is None or twist == Twist() or not len(targets) or self._turning():
            return twist
        off = float(np.linalg.norm(targets[-1] - np.asarray(state.odom_pose)[:2]))
        speed = math.hypot(twist.vx, twist.vy)
        if off < 0.4 and speed > 1e-9:
            k = 0.195 / speed
            return Twist(twist.vx * k, twist.vy * k, twist.wz)
        return twist

    def _turning(self) -> bool:
        return self._phase.value in ("turn", "hold", "correct")


class FollowsBaseWaypoints(FollowerController):
    """Places ``base_waypoints`` from the pose at its first step instead of following the
    odometry-placed plan (caught by ``latency-1.5-async``: the plan is 1.5 s old)."""

    def set_plan(self, plan: Plan) -> None:
        self._late: Plan | None = plan

    def step(self, state: ControlInput) -> Twist | None:
        late = getattr(self, "_late", None)
        if late is not None:
            self._late = None
            pts = np.asarray(late.base_waypoints, dtype=np.float64).reshape(-1, 2)
            world = _place(np.asarray(state.odom_pose, dtype=np.float64), pts)
            super().set_plan(
                Plan(
                    odom_waypoints=world,
                    base_waypoints=pts,
                    capture_odom_pose=np.asarray(state.odom_pose),
                    stop_at_end=late.stop_at_end,
                )
            )
        return super().step(state)


def _place(pose: np.ndarray, base_xy: np.ndarray) -> np.ndarray:
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    rot = np.array([[c, -s], [s, c]])
    return base_xy @ rot.T + pose[:2]


class CutsCorners(FollowerController):
    """Drives at full speed straight for the last waypoint while turning (no turn in place, no
    slowing down, the stop not predicted): sweeps wide arcs through doorways (caught by
    ``doorway``)."""

    def step(self, state: ControlInput) -> Twist | None:
        twist = super().step(state)
        if twist is None or twist == Twist() or self._phase.value != "follow":
            return twist
        cfg = self.config
        return Twist(cfg.max_vx, 0.0, twist.wz)


@dataclass(frozen=True, kw_only=True)
class CreepConfig:
    """Settings of :class:`CreepController`."""

    dt: float = 0.1
    vx: float = 0.3
    steps: int = 4


class CreepController:
    """Sends ``vx`` straight ahead for ``steps`` periods per request, then is done: a controller
    whose every twist a test can recognise on the wire (deploy) or in the record (run)."""

    Config = CreepConfig

    def __init__(self, config: CreepConfig, *, profile: ResponseProfile | None = None) -> None:
        self.config, self.dt = config, config.dt
        self._left = 0

    def reset(self) -> None:
        self._left = 0

    def set_plan(self, plan: Plan) -> None:
        self._left = self.config.steps

    def request_turn(self, turn: TurnRequest) -> None:
        self._left = self.config.steps

    def step(self, state: ControlInput) -> Twist | None:
        if self._left <= 0:
            return None
        self._left -= 1
        return Twist(self.config.vx, 0.0, 0.0)

    def sent(self, twist: Twist | None, dt: float) -> None: ...
