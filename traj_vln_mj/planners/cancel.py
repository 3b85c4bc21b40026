"""Cooperative cancellation of a planner call (the server's answer to ``--timeout-s``).

A planner that can stop part-way through a call has a ``cancel`` attribute (a
:class:`threading.Event`, or None): :class:`Cancellable`. The planner server gives it an event,
clears it before each call and sets it when the call runs past its timeout; the planner checks it
at every step of its work (a VLM at every decoding step, through :func:`stopping_criteria`) and
returns early, so the call ends, the server's lock is released and the next request is served.
"""

from __future__ import annotations

import threading
from typing import Any, Protocol, runtime_checkable


class CancelEvent(Protocol):
    """What a planner reads of its cancel event: a :class:`threading.Event`, or an event-like
    view such as :class:`~traj_vln_mj.interrupts.SignalEvent`."""

    def is_set(self) -> bool:
        """True once the call should stop."""


@runtime_checkable
class Cancellable(Protocol):
    """A planner whose calls stop early once ``cancel`` is set (None: no event given)."""

    cancel: threading.Event | CancelEvent | None


def stopping_criteria(cancel: CancelEvent | None) -> Any:
    """A transformers ``StoppingCriteriaList`` that ends ``generate`` at the next decoding step
    once ``cancel`` is set (None for no event: ``generate``'s default)."""
    if cancel is None:
        return None
    import torch
    from transformers import StoppingCriteria, StoppingCriteriaList

    event = cancel

    class _OnEvent(StoppingCriteria):
        def __call__(self, input_ids: torch.Tensor, scores: Any, **kwargs: Any) -> torch.Tensor:
            stop = event.is_set()
            return torch.full(
                (input_ids.shape[0],), stop, dtype=torch.bool, device=input_ids.device
            )

    return StoppingCriteriaList([_OnEvent()])


__all__ = ["CancelEvent", "Cancellable", "stopping_criteria"]
