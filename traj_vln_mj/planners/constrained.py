"""Grammar-constrained greedy decoding for the two answers (token-level, any byte-level vocab).

Each grammar is a small deterministic automaton over the BYTES of the answer (so a ``←``
split over several byte-level tokens is fine):

- :class:`Stage1Grammar`: ``STOP`` | ``↓`` | 1..``max_turn_steps`` ``←`` | the same of ``→``;
- :class:`TrajectoryGrammar`: ``[u,v]`` points separated by one space, 1..``max_points`` of them,
  each coordinate written as :func:`traj_vln_mj.grammar.format_trajectory` writes it (``decimals``
  decimals, no leading zeros, value within ``[0, scale]``).

:class:`TokenConstraint` maps a grammar onto a tokenizer: at each step the tokens whose bytes keep
the answer a valid prefix are allowed, plus the end-of-sequence tokens once the answer is complete
(and, as an escape, when nothing else is allowed). ``logits_processor()`` wraps it for
``model.generate`` (torch imported there). The decoded text still goes through the grammar parser.

:func:`answer_token_budget` is the token budget an answer needs under a tokenizer: the tokens of the
longest answer the grammar allows (each grammar lists its ``longest_answers()``) plus one end token.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from traj_vln_mj.grammar import (
    LEFT_TEXT,
    LOOK_DOWN_TEXT,
    MAX_TURN_STEPS,
    RIGHT_TEXT,
    STOP_TEXT,
    format_trajectory,
)

#: Normalized coordinates whose formatting is the widest (1.0 writes the scale itself) or varies
#: the digits (a tokenizer may merge some digit runs): the candidates of the longest answer.
_WIDE_COORDINATES = (1.0, 0.987654321, 0.123456789, 0.5)


class Stage1Grammar:
    """Bytes automaton of a stage-1 answer. States are the (short) prefixes themselves."""

    def __init__(self, max_turn_steps: int = MAX_TURN_STEPS) -> None:
        self.max_turn_steps = max_turn_steps
        self._words = (STOP_TEXT.encode(), LOOK_DOWN_TEXT.encode())
        self._arrows = (LEFT_TEXT.encode(), RIGHT_TEXT.encode())
        self.alphabet = frozenset(b"".join((*self._words, *self._arrows)))

    def start(self) -> bytes:
        return b""

    def step(self, state: bytes | None, data: bytes) -> bytes | None:
        """The state after ``data`` (None = dead)."""
        if state is None:
            return None
        s = state + data
        return s if self._valid_prefix(s) else None

    def _valid_prefix(self, s: bytes) -> bool:
        if any(w.startswith(s) for w in self._words):
            return True
        for arrow in self._arrows:
            n, rest = divmod(len(s), len(arrow))
            if n + (1 if rest else 0) > self.max_turn_steps:
                continue
            if s == arrow * n + arrow[:rest]:
                return True
        return False

    @property
    def max_min_bytes(self) -> int:
        """An upper bound of :meth:`min_bytes_to_complete` over live states."""
        return max(len(w) for w in (*self._words, *self._arrows))

    def longest_answers(self) -> list[str]:
        """Every answer that may be the longest in tokens: the words and the longest arrow runs."""
        return [
            STOP_TEXT,
            LOOK_DOWN_TEXT,
            *(a * self.max_turn_steps for a in (LEFT_TEXT, RIGHT_TEXT)),
        ]

    def min_bytes_to_complete(self, state: bytes | None) -> float:
        """Fewest bytes that complete the answer from ``state`` (inf if dead)."""
        if state is None:
            return float("inf")
        if self.complete(state):
            return 0
        best = min(
            (len(w) - len(state) for w in self._words if w.startswith(state)), default=float("inf")
        )
        for arrow in self._arrows:
            rest = len(state) % len(arrow)
            if rest and state.endswith(arrow[:rest]) and self._valid_prefix(state):
                best = min(best, len(arrow) - rest)
        return best

    def complete(self, state: bytes | None) -> bool:
        if state is None:
            return False
        if state in self._words:
            return True
        return any(
            len(state) >= len(a)
            and len(state) % len(a) == 0
            and state == a * (len(state) // len(a))
            for a in self._arrows
        )


class TrajectoryGrammar:
    """Bytes automaton of ``[u,v] [u,v] ...``.

    State: ``(phase, number_so_far, points_done)`` with phase one of ``open`` (expects ``[``),
    ``u``, ``v`` (inside a number), ``after`` (after ``]``: a space or the end), ``space``.
    """

    def __init__(self, *, scale: float = 1.0, decimals: int = 3, max_points: int = 16) -> None:
        self.scale = float(scale)
        self.decimals = int(decimals)
        self.max_points = int(max_points)
        self.alphabet = frozenset(b"0123456789.,[] ")

    def start(self) -> tuple[str, str, int]:
        return ("open", "", 0)

    def step(self, state: Any, data: bytes) -> Any:
        for byte in data:
            if state is None:
                return None
            state = self._step1(state, chr(byte))
        return state

    def _number_ok(self, num: str) -> bool:
        """Can ``num`` (a prefix of a number) still end as a valid coordinate?"""
        if num.count(".") > 1:
            return False
        int_part, _, frac = num.partition(".")
        if len(int_part) > 1 and int_part[0] == "0":
            return False
        if len(frac) > self.decimals or ("." in num and self.decimals == 0):
            return False
        if not int_part:
            return False
        return float(num + ("0" if num.endswith(".") else "")) <= self.scale + 1e-12

    def _number_complete(self, num: str) -> bool:
        if not num:
            return False
        if self.decimals == 0:
            return "." not in num
        _, dot, frac = num.partition(".")
        return bool(dot) and len(frac) == self.decimals

    def _step1(self, state: tuple[str, str, int], c: str) -> Any:
        phase, num, done = state
        if phase == "open":
            return ("u", "", done) if c == "[" else None
        if phase == "space":
            return ("u", "", done) if c == "[" else None
        if phase == "after":
            return ("space", "", done) if c == " " and done < self.max_points else None
        # inside u or v
        if c.isdigit() or c == ".":
            new = num + c
            return (phase, new, done) if self._number_ok(new) else None
        if c == "," and phase == "u" and self._number_complete(num):
            return ("v", "", done)
        if c == "]" and phase == "v" and self._number_complete(num):
            return ("after", "", done + 1)
        return None

    def complete(self, state: Any) -> bool:
        return state is not None and state[0] == "after" and state[2] >= 1

    def _rest_of_number(self, num: str) -> int:
        if self._number_complete(num):
            return 0
        if self.decimals == 0:
            return 1
        if not num:
            return 2 + self.decimals
        if "." not in num:
            return 1 + self.decimals
        return self.decimals - len(num.partition(".")[2])

    @property
    def max_min_bytes(self) -> int:
        """An upper bound of :meth:`min_bytes_to_complete` over live states."""
        return 3 + 2 * self._rest_of_number("")

    def longest_answers(self) -> list[str]:
        """``max_points`` points at the format's widest coordinates, as the planner writes them.

        One candidate per coordinate of ``_WIDE_COORDINATES`` (all of them the widest this
        ``scale``/``decimals`` allows or as wide with other digits), written by
        :func:`traj_vln_mj.grammar.format_trajectory`, so each is an answer the grammar accepts.
        """
        answers = []
        for value in _WIDE_COORDINATES:
            uv = np.full((self.max_points, 2), value)
            text = format_trajectory(uv, scale=self.scale, decimals=self.decimals)
            if self.complete(self.step(self.start(), text.encode())):
                answers.append(text)
        return answers

    def min_bytes_to_complete(self, state: Any) -> float:
        """Fewest bytes that complete the answer from ``state`` (inf if dead)."""
        if state is None:
            return float("inf")
        phase, num, _ = state
        point = 3 + 2 * self._rest_of_number("")
        if phase == "after":
            return 0
        if phase in ("open", "space"):
            return point
        if phase == "u":
            return self._rest_of_number(num) + 2 + self._rest_of_number("")
        return self._rest_of_number(num) + 1


#: Answer prefixes whose grammar state a :class:`TokenConstraint` remembers before it forgets all.
_MAX_REMEMBERED_STATES = 200_000


def forced_positions(constraint: TokenConstraint, ids: Sequence[int]) -> list[int]:
    """Indices ``i`` of ``ids`` (an answer's tokens) where the grammar allows only ``ids[i]``
    after ``ids[:i]``: the tokens decoding appends without a model step of their own."""
    return [i for i, t in enumerate(ids) if constraint.allowed(ids[:i]) == [t]]


def answer_token_budget(grammar: Any, tokenizer: Any) -> tuple[int, str]:
    """``(tokens, answer)``: the most tokens any of ``grammar.longest_answers()`` takes under
    ``tokenizer`` plus one end token, and that answer.

    Under the Qwen tokenizers every digit is one token, so a point ``[0.123,0.456]`` costs 13 tokens
    (the separating space merges with the next ``[``): 16 points take 208 tokens, 209 with the end.
    The constraint may pick finer tokens than the canonical tokenization; it then closes the answer
    early (fewer points) rather than overrun the budget.
    """
    best = max(
        grammar.longest_answers(),
        key=lambda text: len(tokenizer.encode(text, add_special_tokens=False)),
    )
    return len(tokenizer.encode(best, add_special_tokens=False)) + 1, best


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2 / Qwen byte-level BPE alphabet: byte -> printable character."""
    bs = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs), strict=True))


_UNICODE_TO_BYTE = {c: b for b, c in _bytes_to_unicode().items()}


def token_bytes(tokenizer: Any) -> list[bytes | None]:
    """The bytes each token id stands for (None for special / added tokens)."""
    special = set(getattr(tokenizer, "all_special_ids", []) or [])
    added = set(getattr(tokenizer, "added_tokens_decoder", {}) or {})
    vocab = tokenizer.get_vocab()
    size = max(len(tokenizer), max(vocab.values()) + 1)
    out: list[bytes | None] = [None] * size
    for piece, idx in vocab.items():
        if idx in special or idx in added:
            continue
        if all(ch in _UNICODE_TO_BYTE for ch in piece):
            out[idx] = bytes(_UNICODE_TO_BYTE[ch] for ch in piece)
        else:  # not byte-level (e.g. sentencepiece): fall back to decoding the single token
            out[idx] = tokenizer.decode([idx]).encode("utf-8")
    return out


class TokenConstraint:
    """Allowed next tokens of a grammar over a tokenizer's vocabulary."""

    def __init__(
        self, grammar: Any, vocab_bytes: Sequence[bytes | None], eos_ids: Iterable[int]
    ) -> None:
        self.grammar = grammar
        self.eos_ids = sorted(set(eos_ids))
        alphabet = grammar.alphabet
        # only tokens made of the grammar's bytes can ever be allowed
        self._candidates = [
            (i, b) for i, b in enumerate(vocab_bytes) if b and all(x in alphabet for x in b)
        ]
        self._cache: dict[Any, list[int]] = {}
        self._states: dict[tuple[int, ...], Any] = {}
        self._eos_set = frozenset(self.eos_ids)
        self._bytes = vocab_bytes

    def state_of(self, generated: Sequence[int]) -> Any:
        """The grammar state after ``generated`` (answers are decoded a token at a time, so the
        state of ``generated[:-1]`` is usually remembered: one step instead of all of them)."""
        key = tuple(generated)
        end = next((i for i, t in enumerate(key) if t in self._eos_set), None)
        if end is not None:  # what follows an end token does not count
            key = key[:end]
        if key in self._states:
            return self._states[key]
        if key and key[:-1] in self._states:
            state, tail = self._states[key[:-1]], key[-1:]
        else:
            state, tail = self.grammar.start(), key
        for t in tail:
            data = self._bytes[t] if 0 <= t < len(self._bytes) else None
            state = None if data is None or state is None else self.grammar.step(state, data)
        if len(self._states) > _MAX_REMEMBERED_STATES:
            self._states.clear()
        self._states[key] = state
        return state

    def allowed(self, generated: Sequence[int], remaining: int | None = None) -> list[int]:
        """Token ids allowed after ``generated`` (the answer's tokens so far).

        With ``remaining`` (tokens left in the budget, this one included) a token is allowed only
        if the answer can still be completed in time (single-byte tokens exist in byte-level
        vocabularies, so bytes bound tokens): a capped answer still parses.
        """
        state = self.state_of(generated)
        # beyond this budget every live next state can still complete: no filtering needed
        tight = remaining is not None and remaining - 1 < self.grammar.max_min_bytes
        budget = int(remaining) if tight and remaining is not None else None
        key = (state if state is not None else ("<dead>",), budget)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        ids: list[int] = []
        if state is not None:
            for i, b in self._candidates:
                nxt = self.grammar.step(state, b)
                if nxt is None:
                    continue
                if budget is not None and self.grammar.min_bytes_to_complete(nxt) > budget - 1:
                    continue
                ids.append(i)
            if self.grammar.complete(state):
                ids += self.eos_ids
        if not ids:  # dead end: let the model end; the parser reports what was wrong
            ids = list(self.eos_ids)
        self._cache[key] = ids
        return ids

    def logits_processor(self, prompt_length: int, max_new_tokens: int | None = None) -> Any:
        """A ``transformers`` LogitsProcessor masking every token the grammar forbids."""
        import torch
        from transformers import LogitsProcessor

        constraint = self

        class _GrammarLogits(LogitsProcessor):
            def __call__(
                self, input_ids: torch.LongTensor, scores: torch.FloatTensor
            ) -> torch.FloatTensor:
                mask = torch.full_like(scores, float("-inf"))
                for row in range(input_ids.shape[0]):
                    generated = input_ids[row, prompt_length:].tolist()
                    remaining = None if max_new_tokens is None else max_new_tokens - len(generated)
                    allowed = constraint.allowed(generated, remaining)
                    allowed = [a for a in allowed if a < scores.shape[1]]
                    mask[row, allowed] = 0.0
                # transformers types the processor's result FloatTensor; torch's + gives Tensor
                return scores + mask  # type: ignore[return-value]

        return _GrammarLogits()
