"""Batched greedy decoding under an answer grammar, on the model's KV cache (torch, lazily).

One :func:`decode` serves a batch of sequences with one model forward per step:

- **left padding, per-row stopping**: every row's new tokens sit at the right end of the batch
  tensor, padded on the left with masked columns (``attention_mask`` 0); a row that has ended (an
  end token or its budget) is fed a masked pad until the whole batch ends;
- **the grammar per row**: each row's next token is the argmax of its logits over the tokens
  :class:`~traj_vln_mj.planners.constrained.TokenConstraint` allows after that row's answer so far;
- **grammar-forced tokens without a model step**: when the grammar allows exactly one token (a
  ``.``, ``,``, ``]`` after a complete coordinate, the end after the last point) the token is
  appended at once, and fed to the model together with the next chosen token in one forward: the
  forced run costs no decoding step of its own (``forced`` counts them). The answer is the same as
  decoding them one by one: the only allowed token is also the argmax;
- **reusable prefixes**: a row may start from a :class:`RowPrefix` (the keys and values of tokens
  a previous call already encoded, e.g. stage 1's prompt and answer for stage 2); only the tokens
  after it are encoded. Each row's cache comes back as a :class:`RowPrefix` for the next call.

Positions are given explicitly (the multimodal RoPE positions of the Qwen-VL models, ``(3, n)`` a
row, from the model's own ``get_rope_index``): a new token's position is its row's previous one
plus 1, so a row's positions do not depend on its padding. Timings (:class:`DecodeStats`) split a
call into prefill (the first forward, vision encoder included), decode (later forwards) and the
grammar (allowed-token sets and masks), measured with the device synchronised.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class RowPrefix:
    """Tokens of one sequence already in a KV cache.

    ``ids``: the token ids the cache holds, in order; ``layers``: per layer ``(keys, values)``,
    each ``[1, kv_heads, len(ids), head_dim]`` (RoPE already applied); ``next_position``: the
    RoPE position of the token that follows.
    """

    ids: tuple[int, ...]
    layers: tuple[tuple[Any, Any], ...]
    next_position: int


@dataclass
class RowInput:
    """One sequence of a batch: ``ids`` to encode at RoPE ``positions`` (``(3, len(ids))``
    long tensor), after ``prefix`` (None: from scratch); ``pixel_values`` / ``image_grid_thw`` of
    the images whose tokens are among ``ids`` (None: none); ``budget``: most new tokens."""

    ids: list[int]
    positions: Any
    budget: int
    prefix: RowPrefix | None = None
    pixel_values: Any = None
    image_grid_thw: Any = None


@dataclass
class DecodeStats:
    """Where a :func:`decode` call's time went (seconds) and what it did."""

    prefill_s: float = 0.0
    decode_s: float = 0.0
    grammar_s: float = 0.0
    forwards: int = 0
    new_tokens: int = 0
    forced: int = 0
    prompt_tokens: list[int] = field(default_factory=list)
    reused_tokens: list[int] = field(default_factory=list)

    @property
    def total_s(self) -> float:
        return self.prefill_s + self.decode_s + self.grammar_s


@dataclass(frozen=True)
class DecodeResult:
    """Per row: the new tokens (the end token included when one was chosen) and the row's cache
    after them (:class:`RowPrefix`, None unless asked for); the call's :class:`DecodeStats`."""

    tokens: list[list[int]]
    prefixes: list[RowPrefix | None]
    stats: DecodeStats


def _sync(device: Any) -> None:
    import torch

    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def _forward(model: Any, **kwargs: Any) -> Any:
    """``model(**kwargs)`` with the cache argument under the name this transformers takes."""
    cache = kwargs.pop("cache")
    name = "cache" if "cache" in _forward_params(model) else "past_key_values"
    return model(**kwargs, **{name: cache}, use_cache=True, logits_to_keep=1)


_PARAMS: dict[type, frozenset[str]] = {}


def _forward_params(model: Any) -> frozenset[str]:
    import inspect

    cls = type(model)
    if cls not in _PARAMS:
        _PARAMS[cls] = frozenset(inspect.signature(cls.forward).parameters)
    return _PARAMS[cls]


class _Chooser:
    """Next tokens under the grammar, with the allowed-id tensors cached per allowed set."""

    def __init__(self, constraint: Any, constrained: bool, eos_ids: Sequence[int]) -> None:
        self.constraint = constraint
        self.constrained = constrained
        self.eos = frozenset(eos_ids)
        self._tensors: dict[int, Any] = {}

    def allowed(self, generated: list[int], remaining: int) -> list[int] | None:
        if not self.constrained:
            return None
        return self.constraint.allowed(generated, remaining)

    def pick(self, logits_row: Any, allowed: list[int] | None) -> int:
        import torch

        if allowed is None:
            return int(torch.argmax(logits_row))
        key = id(allowed)
        ids = self._tensors.get(key)
        if ids is None:
            ids = torch.tensor(
                sorted(a for a in allowed if a < logits_row.shape[-1]), device=logits_row.device
            )
            self._tensors[key] = ids
        return int(ids[torch.argmax(logits_row[ids])])


def decode(
    model: Any,
    rows: Sequence[RowInput],
    *,
    constraint: Any,
    constrained: bool,
    eos_ids: Sequence[int],
    pad_id: int,
    dtype: Any,
    device: Any,
    force: bool = True,
    keep_cache: bool = False,
    cancel: threading.Event | None = None,
) -> DecodeResult:
    """Greedy-decode every row of ``rows`` in one batch (see the module doc).

    ``force``: append grammar-forced tokens without a model step (False: one step per token, the
    reference). ``keep_cache``: return each row's :class:`RowPrefix`. ``cancel``: once set, every
    row ends at the next step.
    """
    import torch

    stats = DecodeStats(
        prompt_tokens=[len(r.ids) + (len(r.prefix.ids) if r.prefix else 0) for r in rows],
        reused_tokens=[len(r.prefix.ids) if r.prefix else 0 for r in rows],
    )
    chooser = _Chooser(constraint, constrained, eos_ids)
    n = len(rows)
    with torch.inference_mode():
        _sync(device)
        t0 = time.perf_counter()
        cache, mask, fed = _prefill_cache(model, rows, device)
        inputs = _prefill_inputs(rows, pad_id, device, dtype)
        mask = torch.cat([mask, inputs.pop("new_mask")], dim=1)
        out = _forward(model, **inputs, attention_mask=mask, cache=cache)
        logits = out.logits[:, -1, :].float()
        _sync(device)
        stats.prefill_s = time.perf_counter() - t0
        stats.forwards = 1
        next_pos = [int(r.positions.max()) + 1 for r in rows]
        for i, r in enumerate(rows):
            fed[i].extend(r.ids)
        generated: list[list[int]] = [[] for _ in range(n)]
        live = [r.budget > 0 for r in rows]
        while True:
            t1 = time.perf_counter()
            stop = cancel is not None and cancel.is_set()  # this token, then no more
            pending = _choose(rows, logits, generated, live, chooser, force and not stop, stats)
            if stop:
                live = [False] * n
            stats.grammar_s += time.perf_counter() - t1
            if not any(live):
                break
            t2 = time.perf_counter()
            width = max(len(p) for i, p in enumerate(pending) if live[i])
            ids = torch.full((n, width), pad_id, dtype=torch.long)
            new_mask = torch.zeros((n, width), dtype=mask.dtype)
            pos = torch.zeros((3, n, width), dtype=torch.long)
            for i, p in enumerate(pending):
                if not live[i] or not p:
                    continue
                k = len(p)
                ids[i, width - k :] = torch.tensor(p)
                new_mask[i, width - k :] = 1
                pos[:, i, width - k :] = torch.arange(next_pos[i], next_pos[i] + k)
                next_pos[i] += k
                fed[i].extend(p)
            mask = torch.cat([mask, new_mask.to(device)], dim=1)
            out = _forward(
                model,
                input_ids=ids.to(device),
                attention_mask=mask,
                position_ids=pos.to(device),
                cache=cache,
            )
            logits = out.logits[:, -1, :].float()
            _sync(device)
            stats.decode_s += time.perf_counter() - t2
            stats.forwards += 1
        stats.new_tokens = sum(len(g) for g in generated)
        prefixes: list[RowPrefix | None] = [None] * n
        if keep_cache:
            prefixes = _row_prefixes(cache, mask, fed, next_pos)
    return DecodeResult(tokens=generated, prefixes=prefixes, stats=stats)


def _choose(
    rows: Sequence[RowInput],
    logits: Any,
    generated: list[list[int]],
    live: list[bool],
    chooser: _Chooser,
    force: bool,
    stats: DecodeStats,
) -> list[list[int]]:
    """Each live row's next token (from ``logits``) and the forced tokens after it: the tokens to
    feed next (``live`` updated: False once a row chose an end token or spent its budget)."""
    pending: list[list[int]] = [[] for _ in rows]
    for i, row in enumerate(rows):
        if not live[i]:
            continue
        gen = generated[i]
        tok = chooser.pick(logits[i], chooser.allowed(gen, row.budget - len(gen)))
        while True:
            gen.append(tok)
            if tok in chooser.eos or len(gen) >= row.budget:
                live[i] = False  # the last token is never fed: the cache ends before it
                break
            pending[i].append(tok)
            if not force:
                break
            nxt = chooser.allowed(gen, row.budget - len(gen))
            if nxt is None or len(nxt) != 1:
                break
            tok = nxt[0]
            stats.forced += 1
    return pending


def _prefill_cache(model: Any, rows: Sequence[RowInput], device: Any) -> tuple[Any, Any, list]:
    """A cache holding every row's prefix, left-padded to the longest (masked), its mask and
    each row's cached ids."""
    import torch
    from transformers import DynamicCache

    fed = [list(r.prefix.ids) if r.prefix else [] for r in rows]
    longest = max(len(f) for f in fed)
    mask = torch.zeros((len(rows), longest), dtype=torch.long, device=device)
    if longest == 0:
        return DynamicCache(), mask, fed
    template = next(r.prefix for r in rows if r.prefix is not None and r.prefix.ids)
    layers = []
    for li, (k0, v0) in enumerate(template.layers):
        ks, vs = [], []
        for i, r in enumerate(rows):
            m = len(fed[i])
            shape_k = (1, k0.shape[1], longest - m, k0.shape[3])
            shape_v = (1, v0.shape[1], longest - m, v0.shape[3])
            pad_k = torch.zeros(shape_k, dtype=k0.dtype, device=k0.device)
            pad_v = torch.zeros(shape_v, dtype=v0.dtype, device=v0.device)
            if m and r.prefix is not None:  # m > 0 only with a prefix
                k, v = r.prefix.layers[li]
                ks.append(torch.cat([pad_k, k], dim=2))
                vs.append(torch.cat([pad_v, v], dim=2))
            else:
                ks.append(pad_k)
                vs.append(pad_v)
            mask[i, longest - m :] = 1
        layers.append((torch.cat(ks, dim=0), torch.cat(vs, dim=0)))
    return DynamicCache(layers), mask, fed


def _prefill_inputs(rows: Sequence[RowInput], pad_id: int, device: Any, dtype: Any) -> dict:
    """The first forward's inputs: every row's new ids left-padded, positions, images."""
    import torch

    n, width = len(rows), max(len(r.ids) for r in rows)
    ids = torch.full((n, width), pad_id, dtype=torch.long)
    new_mask = torch.zeros((n, width), dtype=torch.long)
    pos = torch.zeros((3, n, width), dtype=torch.long)
    for i, r in enumerate(rows):
        k = len(r.ids)
        if k:
            ids[i, width - k :] = torch.tensor(r.ids)
            new_mask[i, width - k :] = 1
            pos[:, i, width - k :] = r.positions
    inputs: dict[str, Any] = {
        "input_ids": ids.to(device),
        "position_ids": pos.to(device),
        "new_mask": new_mask.to(device),
    }
    pixels = [r.pixel_values for r in rows if r.pixel_values is not None]
    if pixels:
        inputs["pixel_values"] = torch.cat(pixels).to(device=device, dtype=dtype)
        grids = [r.image_grid_thw for r in rows if r.image_grid_thw is not None]
        inputs["image_grid_thw"] = torch.cat(grids).to(device)
    return inputs


def _row_prefixes(cache: Any, mask: Any, fed: list[list[int]], next_pos: list[int]) -> list:
    """Each row's valid cache columns (mask 1, in order) as a :class:`RowPrefix`."""
    out = []
    layers = [(layer.keys, layer.values) for layer in cache.layers]
    for i, ids in enumerate(fed):
        cols = mask[i].nonzero().flatten()
        kept = tuple((k[i : i + 1, :, cols, :], v[i : i + 1, :, cols, :]) for k, v in layers)
        if len(cols) != len(ids):  # pragma: no cover - bookkeeping invariant
            raise RuntimeError(f"row {i}: {len(cols)} cached columns for {len(ids)} tokens")
        out.append(RowPrefix(ids=tuple(ids), layers=kept, next_position=next_pos[i]))
    return out
