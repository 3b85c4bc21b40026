"""Unitree's controller in front of the walking policy: the physics plant's command front end.

A real G1 walks on Unitree's locomotion controller, whose command handling the response profile
describes (:class:`~traj_vln_mj.control.response.CommandResponse`): every ``SetVelocity`` replaces
the previous one and lapses after its duration, speeds below the dead bands are zero, larger ones
are clipped to the speed limits, and the controller acts ``latency_s`` late. The physics plant's
walking policy has none of that but its own latency (:data:`POLICY_LATENCY_S`, as
:mod:`~traj_vln_mj.control.identify` fits it). :class:`CommandFrontEnd` puts the profile's command
handling in front of the policy: what reaches the policy at time ``t`` is
:meth:`~traj_vln_mj.control.response.ResponseModel.target` (the one implementation of latency,
lapse, dead band and limits) of a response model whose latency is the part the policy does not
already add, ``max(0, latency_s - POLICY_LATENCY_S)``. The gait start hold is left to the policy.

Frames: twists in the base frame (x forward, y left), m/s and rad/s; times in plant seconds.
"""

from __future__ import annotations

import dataclasses

from traj_vln_mj.control.follower import Twist
from traj_vln_mj.control.response import (
    CommandResponse,
    ResponseModel,
    ResponseProfile,
    load_response_profile,
)

#: The walking policy's own command-to-motion latency (s): identify's fit on the physics plant.
POLICY_LATENCY_S = 0.14


def front_end_command(command: CommandResponse) -> CommandResponse:
    """``command`` with the latency the policy does not add itself and no start hold."""
    return dataclasses.replace(
        command, latency_s=max(0.0, command.latency_s - POLICY_LATENCY_S), start_hold_s=0.0
    )


class CommandFrontEnd:
    """Timed commands in, the command in effect at the policy out (see the module doc).

    ``command``: the profile's command section (default: the shipped profile's).
    """

    def __init__(self, command: CommandResponse | None = None) -> None:
        if command is None:
            command = load_response_profile().command
        #: The profile's command section as given (its latency includes the policy's).
        self.command = command
        self._model = ResponseModel(ResponseProfile(command=front_end_command(command)))

    def reset(self) -> None:
        """No command; time 0."""
        self._model.reset()

    def send(self, twist: Twist, duration: float, now: float) -> None:
        """``SetVelocity(twist, duration)`` at plant time ``now`` (replaces the previous one)."""
        self._model.time = float(now)
        self._model.command(twist, duration)

    def target(self, now: float) -> tuple[float, float, float]:
        """The (vx, vy, wz) command the policy gets at plant time ``now``."""
        return self._model.target(float(now))


__all__ = ["POLICY_LATENCY_S", "CommandFrontEnd", "front_end_command"]
