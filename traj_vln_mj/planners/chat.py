"""The paper's two-turn conversation as chat messages (one builder for inference and training).

Stage 1: ``[system], user(instruction, history images, current image)``; the model answers
``STOP`` | ``↓`` | arrows. Stage 2 continues the SAME conversation:
``... assistant(stage-1 answer), user(down-looking image)``; the model answers ``[u,v] ...``.

Messages are in the Hugging Face multimodal chat format that ``processor.apply_chat_template``
takes: ``{"role": ..., "content": [{"type": "text", "text": ...}, {"type": "image", ...}]}``. The
images themselves are passed to the processor separately, in the order they appear (history...,
current, down); :func:`image_order` gives that order. Pure Python: no torch import.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from traj_vln_mj.planners.card import PolicyCard, split_prompt

#: ``(kind, index) -> content item``; kind is "history", "current" or "down".
ImageItem = Callable[[str, int], dict[str, Any]]


def _plain_image(kind: str, index: int) -> dict[str, Any]:
    return {"type": "image"}


def _content(
    template: str, values: dict[str, str], n_history: int, image_item: ImageItem
) -> list[dict[str, Any]]:
    content: list[dict[str, Any]] = []
    for piece in split_prompt(template, values):
        if isinstance(piece, str):
            content.append({"type": "text", "text": piece})
        elif piece[0] == "history":
            content.extend(image_item("history", i) for i in range(n_history))
        else:
            content.append(image_item(piece[0], 0))
    return content


def stage1_messages(
    card: PolicyCard, instruction: str, n_history: int, image_item: ImageItem = _plain_image
) -> list[dict[str, Any]]:
    """The stage-1 conversation (ready for ``add_generation_prompt=True``)."""
    values = {"instruction": instruction, "history_count": str(n_history)}
    messages: list[dict[str, Any]] = []
    if card.system_prompt:
        system = [{"type": "text", "text": card.system_prompt}]
        messages.append({"role": "system", "content": system})
    messages.append(
        {"role": "user", "content": _content(card.stage1_prompt, values, n_history, image_item)}
    )
    return messages


def stage2_messages(
    card: PolicyCard,
    instruction: str,
    n_history: int,
    stage1_answer: str,
    image_item: ImageItem = _plain_image,
) -> list[dict[str, Any]]:
    """Stage 1's conversation + its answer + the user turn with the down-looking image."""
    values = {"instruction": instruction, "history_count": str(n_history)}
    messages = stage1_messages(card, instruction, n_history, image_item)
    messages.append({"role": "assistant", "content": [{"type": "text", "text": stage1_answer}]})
    messages.append(
        {"role": "user", "content": _content(card.stage2_prompt, values, n_history, image_item)}
    )
    return messages


def image_order(card: PolicyCard, n_history: int, *, stage: int) -> list[tuple[str, int]]:
    """``(kind, index)`` of the images in the order the messages reference them."""
    order: list[tuple[str, int]] = []

    def record(kind: str, index: int) -> dict[str, Any]:
        order.append((kind, index))
        return {"type": "image"}

    if stage == 1:
        stage1_messages(card, "", n_history, record)
    else:
        stage2_messages(card, "", n_history, "", record)
    return order
