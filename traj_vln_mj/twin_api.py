"""What the G1's high-level ``"sport"`` API accepts: the API list, the FSM rules, the codes, the
speed limits (pure, except :func:`loco_apis`, which reads the pinned SDK).

The twin (:mod:`traj_vln_mj.twin`) answers every API the pinned SDK's ``LocoClient.Init``
registers (:func:`loco_apis`, generated, never hand-kept) by these rules. Each value says where it
comes from; "assumed" where no public source gives it (the table in docs/deploy.md lists them all).

FSM ids (``SetFsmId`` 7101; facts.md, the SDK's ``LocoClient`` wrappers): 0 zero torque, 1 damp,
3 sit, 4 stand (locked standing, assumed), 200 start (older firmware), 500 walk (current
firmware), 501 and 801 walking variants (assumed), 702 lie to stand up, 706 squat to stand up /
stand up to squat. Transitions (:func:`fsm_transition_allowed`, assumed from the order of
Unitree's G1 high-level example: damp, stand up, start): 0 and 1 are reachable from every state
(the stop a person asks for is never refused), except that zero torque leads only to damp; from
passive (0, 1) the robot stands up (4, 702, 706); from standing or walking it walks, sits (3),
squats (706) or stands (4); from sitting it stands up (706, 4). Anything else is refused with
:data:`INVALID_FSM_ID` (7302), the state unchanged.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

from traj_vln_mj.control.follower import Twist

# -- codes -----------------------------------------------------------------------------------------


class LocoCode(IntEnum):
    """G1 loco error codes (Unitree's C++ SDK ``g1_loco_error.hpp``; facts.md)."""

    OK = 0
    #: "LocoState not available": the call is not possible in the current FSM state.
    LOCO_STATE_NOT_AVAILABLE = 7301
    #: An unknown FSM id, or a transition the FSM does not make.
    INVALID_FSM_ID = 7302
    #: An unknown arm task id (``SetArmTask`` 7106).
    INVALID_TASK_ID = 7303


#: The SDK's RPC codes where they apply (``unitree_sdk2py/rpc/internal.py``).
RPC_ERR_SERVER_INTERNAL = 3202
RPC_ERR_SERVER_API_NOT_IMPL = 3203
RPC_ERR_SERVER_API_PARAMETER = 3204

INVALID_FSM_ID = LocoCode.INVALID_FSM_ID

# -- the API list (generated from the pinned SDK) -------------------------------------------------


class LocoApi(NamedTuple):
    """One registered API: its id and its name (``ROBOT_API_ID_LOCO_SET_FSM_ID`` -> SetFsmId)."""

    id: int
    name: str


def _camel(constant: str) -> str:
    suffix = constant.removeprefix("ROBOT_API_ID_LOCO_")
    return "".join(part.capitalize() for part in suffix.split("_"))


def loco_apis() -> tuple[LocoApi, ...]:
    """The APIs the pinned SDK's ``LocoClient.Init`` registers, in its order, named after their
    ``g1_loco_api`` constants (the SDK is imported; its DDS is not touched)."""
    from unitree_sdk2py.g1.loco import g1_loco_api as api
    from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

    registered: list[int] = []

    class _Recorder:
        def _SetApiVerson(self, version: str) -> None:  # noqa: N802 - the SDK's (misspelt) name
            pass

        def _RegistApi(self, api_id: int, proxy: int) -> None:  # noqa: N802, ARG002
            registered.append(int(api_id))

    LocoClient.Init(_Recorder())
    names = {
        int(v): _camel(k)
        for k, v in vars(api).items()
        if re.fullmatch(r"ROBOT_API_ID_LOCO_[A-Z_]+", k) and isinstance(v, int)
    }
    return tuple(LocoApi(i, names.get(i, f"Api{i}")) for i in registered)


# -- the FSM ---------------------------------------------------------------------------------------

ZERO_TORQUE = 0
DAMP = 1
SIT = 3
STAND = 4
START = 200
WALK = 500
LIE_TO_STAND = 702
SQUAT_STAND = 706

PASSIVE_FSM: frozenset[int] = frozenset({ZERO_TORQUE, DAMP})
STANDING_FSM: frozenset[int] = frozenset({STAND, LIE_TO_STAND, SQUAT_STAND})
SITTING_FSM: frozenset[int] = frozenset({SIT})
#: Walking states (the states in which ``SetVelocity`` is accepted; facts.md: 500, was 200).
WALKING_FSM: frozenset[int] = frozenset({START, WALK, 501, 801})
KNOWN_FSM: frozenset[int] = PASSIVE_FSM | STANDING_FSM | SITTING_FSM | WALKING_FSM


def fsm_transition_allowed(
    current: int, target: int, walking: frozenset[int] = WALKING_FSM
) -> bool:
    """Whether the FSM goes from ``current`` to ``target`` (module docstring; assumed)."""
    known = KNOWN_FSM | walking
    if target not in known:
        return False
    if current == ZERO_TORQUE:
        return target in PASSIVE_FSM
    if target in PASSIVE_FSM:
        return True
    if current in PASSIVE_FSM or current not in known:
        return target in STANDING_FSM
    if current in SITTING_FSM:
        return target in (SQUAT_STAND, STAND, SIT)
    return target in walking | STANDING_FSM | SITTING_FSM  # standing or walking


def fsm_mode(fsm: int, twist: Twist, walking: frozenset[int] = WALKING_FSM) -> int:
    """``GetFsmMode``: 1 while walking under a command above the dead band, else 0 (assumed)."""
    return int(fsm in walking and commanded_motion(twist))


# -- speed limits and dead band ------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SpeedLimits:
    """What the G1's controller does with a commanded twist (base frame, m/s and rad/s).

    ``max_vx`` 0.8 (facts.md: "up to about 0.8"), ``max_vy`` 0.5 (assumed), ``max_wz`` 1.0 (the
    command range of the published G1 velocity policies, assumed for the controller). The dead
    bands: a linear speed below ``dead_band_linear`` 0.19 m/s (just under the 0.20 m/s that moved
    the robot; facts.md: 0.12 does not move it, 0.20 does) or a yaw rate below ``dead_band_yaw``
    0.15 rad/s (assumed) is not walked; the same values as the shipped response profile
    (``assets/g1/response.toml``)."""

    max_vx: float = 0.8
    max_vy: float = 0.5
    max_wz: float = 1.0
    dead_band_linear: float = 0.19
    dead_band_yaw: float = 0.15

    def apply(self, twist: Twist) -> Twist:
        """The twist the controller walks: clipped to the limits, zero inside the dead band."""

        def clip(v: float, lim: float) -> float:
            return max(-lim, min(lim, v))

        vx, vy = clip(twist.vx, self.max_vx), clip(twist.vy, self.max_vy)
        wz = clip(twist.wz, self.max_wz)
        if math.hypot(vx, vy) < self.dead_band_linear:
            vx = vy = 0.0
        if abs(wz) < self.dead_band_yaw:
            wz = 0.0
        return Twist(vx, vy, wz)


G1_SPEED_LIMITS = SpeedLimits()


def commanded_motion(twist: Twist, limits: SpeedLimits = G1_SPEED_LIMITS) -> bool:
    """True when the controller walks ``twist`` (outside the dead band)."""
    return limits.apply(twist) != Twist()


# -- arm tasks, stand height, balance mode -------------------------------------------------------

#: ``SetArmTask`` ids (the SDK's wrappers): WaveHand 0, WaveHand with turn 1, ShakeHand 2, 3.
ARM_TASKS: dict[int, str] = {0: "wave_hand", 1: "wave_hand_turn", 2: "shake_hand", 3: "shake_hand"}
#: Seconds an arm task plays (assumed).
ARM_TASK_SECONDS = 3.0


def arm_task_offsets(task: int, elapsed: float) -> dict[str, float]:
    """Right-arm joint offsets (rad, added to the stand pose) ``elapsed`` s into arm task
    ``task``: the arm rises and lowers over :data:`ARM_TASK_SECONDS` (a half sine); waving (0, 1)
    swings the shoulder roll at 1 Hz, shaking (2, 3) pumps the elbow at 2 Hz. Empty once over.
    A simple motion for the cameras to see, not the robot's (assumed)."""
    if not 0.0 <= elapsed <= ARM_TASK_SECONDS or task not in ARM_TASKS:
        return {}
    lift = math.sin(math.pi * elapsed / ARM_TASK_SECONDS)
    if task in (0, 1):
        return {
            "right_shoulder_pitch_joint": -1.6 * lift,
            "right_shoulder_roll_joint": lift * (-0.3 + 0.3 * math.sin(2 * math.pi * elapsed)),
            "right_elbow_joint": -0.6 * lift,
        }
    return {
        "right_shoulder_pitch_joint": -0.9 * lift,
        "right_elbow_joint": -0.8 * lift + 0.15 * lift * math.sin(4 * math.pi * elapsed),
    }


#: ``SetStandHeight`` extremes the SDK sends (HighStand 2^32-1, LowStand 0) and the pelvis heights
#: (m) they map to (assumed: the stand pose's 0.784 m +- 0.08 m).
HIGH_STAND_VALUE = (1 << 32) - 1
STAND_HEIGHT_RANGE_M = (0.70, 0.86)
#: ``SetBalanceMode`` values (0 balance stand, 1 continuous gait; assumed).
BALANCE_MODES = (0, 1)
#: ``SetSwingHeight`` range (m; assumed).
SWING_HEIGHT_RANGE_M = (0.0, 0.15)
#: ``LowState_.mode_machine`` of a 29-DoF G1 (assumed: no public source).
G1_MODE_MACHINE = 5


def fsm_state_type() -> Any:
    """The IDL type of the FSM state topic (:mod:`traj_vln_mj.fsm_state_idl`; lazy)."""
    from traj_vln_mj.fsm_state_idl import SportModeState_

    return SportModeState_


def fsm_state_message(*, fsm_id: int, fsm_mode: int, task_id: int, task_time: float) -> Any:
    """One FSM state sample (see :func:`fsm_state_type`)."""
    return fsm_state_type()(
        fsm_id=int(fsm_id), fsm_mode=int(fsm_mode), task_id=int(task_id), task_time=float(task_time)
    )


def stand_height_m(value: float) -> float:
    """``SetStandHeight``'s ``data`` -> pelvis height (m): the SDK's extremes map to the range's
    ends, a value inside the range is metres, anything else is clipped to the range."""
    lo, hi = STAND_HEIGHT_RANGE_M
    if value >= HIGH_STAND_VALUE:
        return hi
    return min(hi, max(lo, float(value)))


__all__ = [
    "ARM_TASKS",
    "ARM_TASK_SECONDS",
    "BALANCE_MODES",
    "G1_MODE_MACHINE",
    "G1_SPEED_LIMITS",
    "KNOWN_FSM",
    "PASSIVE_FSM",
    "STANDING_FSM",
    "WALKING_FSM",
    "arm_task_offsets",
    "LocoApi",
    "LocoCode",
    "SpeedLimits",
    "commanded_motion",
    "fsm_mode",
    "fsm_state_message",
    "fsm_state_type",
    "fsm_transition_allowed",
    "loco_apis",
    "stand_height_m",
]
