"""The IDL type of the G1's FSM state topic (``rt/sportmodestate``), which the pinned SDK lacks.

``unitree_hg`` ``SportModeState_`` with ``fsm_id``, ``fsm_mode``, ``task_id`` and ``task_time``:
the fields Unitree's documentation names; their types and order are assumed. Imported lazily
(cyclonedds is an optional dependency); no ``from __future__ import annotations`` here, because
cyclonedds resolves the field types from the annotations themselves.
"""

from dataclasses import dataclass

from cyclonedds.idl import IdlStruct, types


@dataclass
class SportModeState_(IdlStruct, typename="unitree_hg.msg.dds_.SportModeState_"):  # noqa: N801
    """One FSM state sample: FSM id, FSM mode (1 walking under a command), arm task id (-1
    none) and seconds since that task started."""

    fsm_id: types.int32
    fsm_mode: types.int32
    task_id: types.int32
    task_time: types.float32


__all__ = ["SportModeState_"]
