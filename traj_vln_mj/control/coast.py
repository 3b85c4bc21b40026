"""Where the robot comes to rest: the follower's prediction of the controller's latency and coast.

The G1's locomotion controller acts on a command ``latency_s`` late, keeps a command valid for its
duration and slows down over ``tau_stop_s``: a follower that stops commanding when its odometry
reaches the target overshoots it (a 15 degree turn settles near 28 degrees on the response
plant). :class:`CoastPredictor` runs a BELIEVED response profile (by default the shipped
``assets/g1/response.toml``; never read from the simulated plant, so a profile sweep tests it)
in step with the commands the robot really sends, and predicts the base-frame displacement from
now until the robot stands if it sent ``twist`` for one more control period and then zero
(:meth:`CoastPredictor.rest_after`). The loop stops commanding (or commands less) when that
would carry the robot past its target, waits until settled, and closes the loop on odometry.

Frames: displacements ``(dx, dy, dyaw)`` in the base frame now (x forward, y left), metres and
radians; twists in the base frame.
"""

from __future__ import annotations

import numpy as np

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import ResponseModel, ResponseProfile, integrate_pose2d

#: Longest coast (s) a prediction simulates: the robot has stood long before this.
_HORIZON_S = 3.0


class CoastPredictor:
    """The believed controller response, fed with every command sent (see the module doc)."""

    def __init__(self, profile: ResponseProfile, *, command_duration_s: float | None = None):
        self.profile = profile
        self.duration = (
            profile.command.command_duration_s if command_duration_s is None else command_duration_s
        )
        self.model = ResponseModel(profile)

    def reset(self) -> None:
        """The robot stands, nothing sent."""
        self.model.reset()

    def sent(self, twist: Twist, dt: float) -> None:
        """The robot sent ``twist`` and ``dt`` seconds passed."""
        self.model.command(twist, self.duration)
        self.model.advance(dt)

    def waited(self, dt: float) -> None:
        """``dt`` seconds passed with nothing sent."""
        self.model.advance(dt)

    def observe(self, twist: Twist | None, dt: float) -> None:
        """What went out in the last ``dt`` seconds: :meth:`sent` for a twist, :meth:`waited`
        for None (nothing sent, the last command lapses): a controller's ``sent``."""
        if twist is None:
            self.waited(dt)
        else:
            self.sent(twist, dt)

    def rest_after(self, twist: Twist | None, dt: float) -> np.ndarray:
        """Displacement (dx, dy, dyaw) from now until the robot stands, if it sends ``twist``
        for ``dt`` seconds (None: nothing more) and then a zero twist."""
        model = self.model.clone()
        rows = []
        if twist is not None:
            model.command(twist, self.duration)
            rows.append(model.advance(dt))
        model.command(Twist(), 1e6)
        elapsed = 0.0
        while elapsed < _HORIZON_S:
            rows.append(model.advance(0.1))
            elapsed += 0.1
            if not model.walking and not np.any(model.velocity):
                break
        return integrate_pose2d(np.zeros(3), np.concatenate(rows))


__all__ = ["CoastPredictor"]
