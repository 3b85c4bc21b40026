"""A unicycle MPC on CasADi (``--controller mpc``), like InternNav's real-robot client.

Needs the optional extra ``mpc`` (``pip install traj_vln_mj[mpc]``: CasADi with IPOPT); CasADi is
imported when the controller is built. Each control period the controller solves, from the
odometry pose, for ``horizon`` controls ``(v, w)`` of the unicycle ``x' = v cos(yaw)``,
``y' = v sin(yaw)``, ``yaw' = w`` (forward Euler, step ``dt_s``), minimising

    sum_k  q_pos |p_k - r_k|^2  +  r_v v_k^2 + r_w w_k^2  +  r_dv (v_k - v_{k-1})^2
    + r_dw (w_k - w_{k-1})^2  +  q_terminal |p_N - r_N|^2

with ``0 <= v <= v_max`` and ``|w| <= w_max`` (InternNav's defaults: horizon 20, dt 0.1 s,
0.4 m/s, 0.4 rad/s). The reference ``r_k`` walks the plan's polyline (capture position, then
``odom_waypoints``) from the point nearest the robot at ``v_max`` and stops at the last waypoint,
so the robot slows to a stop there. The first control is sent.

With a believed response profile and ``model_latency``, the first ``round(latency_s / dt_s)``
controls are the commands already sent in that window (the robot has not acted on them yet: the
prediction starts where they will have taken it). With ``model_dead_band``, ``v`` is at least
``dead_band_margin`` times the profile's ``dead_band_linear`` while the goal is further than the
reach tolerance, and the final stop is made in time for the predicted coast
(:func:`~traj_vln_mj.control.path_controller.scale_to_rest`). While the path's next point is more
than ``rotate_to_heading_rad`` off the heading, and for turn requests, the robot turns in place
(:func:`~traj_vln_mj.control.path_controller.turn_in_time`). A walk ends within
``reach_tolerance_m`` of the last waypoint or past the line through it across the path; how a
stop or turn that came to rest off target is corrected (a walk back, backward to a waypoint
behind the robot: this problem solved for the flipped pose with ``v`` negated; timed turns once
a predicted correction fails) is :class:`~traj_vln_mj.control.path_controller.PathController`'s.

Frames and units: odometry-frame poses ``(x, y, yaw)`` (m, rad); twists in the base frame now
(m/s, rad/s).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.path_controller import (
    PathController,
    flipped,
    nearest_arc_length,
    point_at,
    polyline_lengths,
    to_base,
    turn_in_time,
)
from traj_vln_mj.control.response import ResponseProfile
from traj_vln_mj.errors import ConfigError, TrajVlnError


class MissingMpcError(TrajVlnError, ImportError):
    """The ``mpc`` extra (CasADi) is not installed."""


@dataclass(frozen=True, kw_only=True)
class MpcConfig:
    """Settings of :class:`MpcController` (m, s, rad; InternNav's horizon, dt and limits)."""

    horizon: int = 20
    dt_s: float = 0.1
    v_max: float = 0.4
    w_max: float = 0.4
    q_pos: float = 10.0
    q_terminal: float = 50.0
    r_v: float = 0.1
    r_w: float = 0.1
    r_dv: float = 1.0
    r_dw: float = 1.0
    #: Model the believed profile's latency (the commands in flight) in the prediction.
    model_latency: bool = True
    #: Keep the speed above the believed dead band while moving; stop in time for the coast.
    model_dead_band: bool = True
    dead_band_margin: float = 1.3
    rotate_to_heading_rad: float = 0.785
    heading_gain: float = 2.0
    reach_tolerance_m: float = 0.05
    #: A robot that came to rest farther than this (m) from the last waypoint walks to it again.
    correct_beyond_m: float = 0.10
    turn_tolerance_rad: float = math.radians(0.5)
    #: Walks or turns again after the robot came to rest off target, at most this often.
    max_corrections: int = 5
    #: Twists at most per walk, turn or correction (then it stops and is judged at rest).
    max_steps: int = 200
    #: A turn is judged once its heading stayed steady this long (s), waiting at most
    #: ``heading_wait_s``.
    heading_hold_s: float = 0.5
    heading_wait_s: float = 4.0

    def __post_init__(self) -> None:
        for name in ("max_corrections", "max_steps", "heading_hold_s", "heading_wait_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"mpc {name} must be >= 0, got {getattr(self, name)}")
        if self.horizon < 2:
            raise ConfigError(f"mpc horizon must be >= 2, got {self.horizon}")
        for name in (
            "dt_s",
            "v_max",
            "w_max",
            "heading_gain",
            "reach_tolerance_m",
            "correct_beyond_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"mpc {name} must be a finite number > 0, got {value}")
        for name in ("q_pos", "q_terminal", "r_v", "r_w", "r_dv", "r_dw"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"mpc {name} must be >= 0, got {getattr(self, name)}")
        if self.dead_band_margin < 1:
            raise ConfigError(f"mpc dead_band_margin must be >= 1, got {self.dead_band_margin}")


def require_casadi() -> Any:
    """The casadi module, or a one-line :class:`MissingMpcError` naming the extra."""
    try:
        import casadi
    except ImportError:
        raise MissingMpcError(
            "--controller mpc needs CasADi: pip install traj_vln_mj[mpc]"
        ) from None
    return casadi


class UnicycleMpc:
    """The horizon problem, built once (parameters: start pose, references, delayed controls,
    the previous control, the speed's lower bound); :meth:`solve` returns the controls (N, 2)."""

    def __init__(self, config: MpcConfig, delay_steps: int) -> None:
        ca = require_casadi()
        self.config, self.delay = config, delay_steps
        n = config.horizon
        opti = ca.Opti()
        u = opti.variable(2, n)
        x0 = opti.parameter(3)
        ref = opti.parameter(2, n)
        u_prev = opti.parameter(2)
        v_min = opti.parameter()
        delayed = opti.parameter(2, max(1, delay_steps))
        cost = 0
        state = x0
        last = u_prev
        for k in range(n):
            ctrl = delayed[:, k] if k < delay_steps else u[:, k]
            state = ca.vertcat(
                state[0] + config.dt_s * ctrl[0] * ca.cos(state[2]),
                state[1] + config.dt_s * ctrl[0] * ca.sin(state[2]),
                state[2] + config.dt_s * ctrl[1],
            )
            weight = config.q_terminal if k == n - 1 else config.q_pos
            cost += weight * ca.sumsqr(state[:2] - ref[:, k])
            if k >= delay_steps:
                cost += config.r_v * u[0, k] ** 2 + config.r_w * u[1, k] ** 2
                cost += config.r_dv * (u[0, k] - last[0]) ** 2
                cost += config.r_dw * (u[1, k] - last[1]) ** 2
            last = ctrl
        opti.minimize(cost)
        opti.subject_to(opti.bounded(v_min, u[0, :], config.v_max))
        opti.subject_to(opti.bounded(-config.w_max, u[1, :], config.w_max))
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti, self._u, self._x0, self._ref = opti, u, x0, ref
        self._u_prev, self._v_min, self._delayed = u_prev, v_min, delayed
        self._guess = np.zeros((2, n))

    def solve(
        self,
        pose: np.ndarray,
        reference: np.ndarray,
        delayed: np.ndarray,
        u_prev: np.ndarray,
        v_min: float,
    ) -> np.ndarray:
        """Optimal controls (N, 2) ``(v, w)`` from ``pose`` (x, y, yaw) tracking ``reference``
        (N, 2); ``delayed`` (D, 2): the controls already in flight (the first D are fixed)."""
        opti = self._opti
        opti.set_value(self._x0, pose)
        opti.set_value(self._ref, reference.T)
        opti.set_value(self._u_prev, u_prev)
        opti.set_value(self._v_min, v_min)
        fixed = np.zeros((2, max(1, self.delay)))
        if self.delay:
            rows = np.asarray(delayed, dtype=np.float64).reshape(-1, 2)[-self.delay :]
            fixed[:, self.delay - len(rows) : self.delay] = rows.T
        opti.set_value(self._delayed, fixed)
        guess = np.clip(
            self._guess, [[v_min], [-self.config.w_max]], [[self.config.v_max], [self.config.w_max]]
        )
        opti.set_initial(self._u, guess)
        try:
            sol = opti.solve()
            u = np.asarray(sol.value(self._u)).reshape(2, -1)
        except RuntimeError:  # not converged: its last iterate is still a feasible command
            u = np.asarray(opti.debug.value(self._u)).reshape(2, -1)
        self._guess = np.hstack([u[:, 1:], u[:, -1:]])
        return u.T


class MpcController(PathController):
    """The unicycle MPC (see the module doc); implements
    :class:`~traj_vln_mj.control.controller.Controller`."""

    Config = MpcConfig

    def __init__(
        self, config: MpcConfig | None = None, *, profile: ResponseProfile | None = None
    ) -> None:
        self.config = config or MpcConfig()
        cfg = self.config
        super().__init__(profile, cfg)
        self.dt = cfg.dt_s
        latency = profile.command.latency_s if profile is not None and cfg.model_latency else 0.0
        delay = min(cfg.horizon - 1, round(latency / cfg.dt_s))
        band = profile.command.dead_band_linear if profile is not None else 0.0
        #: The speed's lower bound while moving (m/s).
        self.v_min = min(cfg.v_max, cfg.dead_band_margin * band) if cfg.model_dead_band else 0.0
        self.min_wz = min(cfg.w_max, self.min_wz)
        self.problem = UnicycleMpc(cfg, delay)
        self._in_flight: deque[tuple[float, float]] = deque(maxlen=max(1, delay))
        self._last = np.zeros(2)

    def reset(self) -> None:
        """No request; the believed robot stands, nothing in flight."""
        super().reset()
        self._last = np.zeros(2)
        self._in_flight.clear()

    def sent(self, twist: Twist | None, dt: float) -> None:
        """Keep the commands in flight and the believed response in step with what went out."""
        sent = (0.0, 0.0) if twist is None else (twist.vx, twist.wz)
        self._in_flight.append(sent)
        self._last = np.asarray(sent)
        super().sent(twist, dt)

    def _path_command(self, pose: np.ndarray) -> Twist | None:
        """The MPC's first free control, a turn toward the path, or None at the goal."""
        cfg = self.config
        path = self._path
        goal = self._goal_base(pose)
        if path is None or goal is None:
            return None
        # a correction to a waypoint behind walks backward: the problem of the flipped pose
        sign = -1.0 if self._reverse else 1.0
        own = flipped(pose) if self._reverse else pose
        self._s = nearest_arc_length(path, own[:2], self._s)
        total = float(polyline_lengths(path)[-1])
        ahead = to_base(own, point_at(path, min(self._s + 0.3, total)))
        bearing = math.atan2(ahead[1], ahead[0])
        if abs(bearing) > cfg.rotate_to_heading_rad:
            return self._turn_command(pose, float(pose[2]) + bearing) or Twist()
        reference = self._reference(path, total)
        flip = np.array([sign, 1.0])
        in_flight = np.asarray(self._in_flight, dtype=np.float64).reshape(-1, 2) * flip
        u = self.problem.solve(own, reference, in_flight, self._last * flip, self.v_min)
        k = self.problem.delay
        twist = Twist(sign * float(u[k, 0]), 0.0, float(u[k, 1]))
        if not cfg.model_dead_band:
            return twist
        return self._stop_in_time(twist, *goal)

    def _reference(self, path: np.ndarray, total: float) -> np.ndarray:
        """(N, 2) reference points along the path from the nearest point at ``v_max``."""
        cfg = self.config
        s = np.minimum(self._s + cfg.v_max * cfg.dt_s * np.arange(1, cfg.horizon + 1), total)
        return np.array([point_at(path, float(v)) for v in s])

    def _turn_command(self, pose: np.ndarray, target_yaw: float) -> Twist | None:
        cfg = self.config
        return turn_in_time(
            float(pose[2]),
            target_yaw,
            max_wz=cfg.w_max,
            min_wz=self.min_wz,
            gain=cfg.heading_gain,
            dt=self.dt,
            tolerance=cfg.turn_tolerance_rad,
            predictor=self.predictor,
        )


__all__ = ["MissingMpcError", "MpcConfig", "MpcController", "UnicycleMpc", "require_casadi"]
