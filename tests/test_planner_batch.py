"""Batched planner calls, stage 1's cache reused by stage 2, grammar-forced tokens (CPU, float32).

The reference is transformers' own ``generate`` one request at a time under the same grammar
(today's decoding). The tiny checkpoints' text weights are redrawn larger (std 0.3) so that the
answers depend on the prompt: a batch then holds answers of different lengths (rows that stop
early) and different texts.
"""

from __future__ import annotations

import numpy as np
import pytest
from tiny_support import load_tokenizer, stage1_request, stage2_request, tiny_card

from traj_vln_mj.grammar import format_trajectory, parse_stage1
from traj_vln_mj.planners.base import (
    ImageConfig,
    SequentialBatch,
    SessionRequest,
    batched,
    has_batch_form,
)
from traj_vln_mj.planners.constrained import (
    TokenConstraint,
    TrajectoryGrammar,
    forced_positions,
    token_bytes,
)

ARCHES = ["qwen3vl", "qwen25vl"]
SMALL = (96, 64)
#: Instructions of very different lengths: prompts of different lengths in one batch.
INSTRUCTIONS = (
    "stop",
    "walk to the door and stop",
    "go",
    "turn left at the big red sofa, then walk along the corridor until the kitchen and stop there",
    "find the bathroom upstairs",
    "exit through the second door on the right",
)
#: Top-2 logit margin under which a divergence counts as a tie (numerics), not a difference.
TIE_MARGIN = 1e-4


@pytest.fixture(scope="module", params=ARCHES)
def planner(request, tmp_path_factory):
    import torch

    from traj_vln_mj.planners import make_planner

    card = tiny_card(
        tmp_path_factory, request.param, current_size=SMALL, down_size=SMALL, max_points=3
    )
    p = make_planner(str(card))
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, w in p.model.named_parameters():
            if w.ndim >= 2 and "visual" not in name:
                w.copy_(torch.randn(w.shape, generator=gen) * 0.3)
    yield p
    p.close()


def _reference(planner, request, stage: int) -> tuple[list[int], list]:
    """transformers' greedy ``generate`` of one request under the grammar: (token ids, the
    masked scores of every step)."""
    import torch
    from transformers import LogitsProcessorList

    conv = (
        planner.stage1_conversation(request) if stage == 1 else planner.stage2_conversation(request)
    )
    inputs = planner.encode(*conv)
    constraint = planner._stage1_constraint if stage == 1 else planner._stage2_constraint
    n = int(inputs["input_ids"].shape[1])
    proc = constraint.logits_processor(n, planner.max_new_tokens[stage])
    with torch.inference_mode():
        out = planner.model.generate(
            **inputs,
            generation_config=planner.generation[stage],
            logits_processor=LogitsProcessorList([proc]),
            output_scores=True,
            return_dict_in_generate=True,
        )
    return out.sequences[0, n:].tolist(), [s[0] for s in out.scores]


def _compare(got: list[int], ref: list[int], scores: list) -> str:
    """ "equal", "tie" (first divergence where the reference's top-2 margin < TIE_MARGIN) or a
    description of a real difference."""
    import torch

    if got == ref:
        return "equal"
    i = next((k for k, (a, b) in enumerate(zip(got, ref, strict=False)) if a != b), None)
    if i is None:
        return f"lengths differ: {len(got)} vs {len(ref)}"
    top = torch.topk(scores[i].float(), 2).values
    margin = float(top[0] - top[1])
    return (
        "tie" if margin < TIE_MARGIN else f"token {i}: {got[i]} vs {ref[i]} (margin {margin:.3g})"
    )


def _check_batch(planner, requests, stage: int, answer) -> dict[str, int]:
    texts = answer([SessionRequest.of(f"ep{i}", r) for i, r in enumerate(requests)])
    tokens = planner.last_call["token_ids"]
    assert planner.last_call["batch"] == len(requests) == len(texts)
    verdicts: dict[str, int] = {}
    for i, request in enumerate(requests):
        ref, scores = _reference(planner, request, stage)
        verdict = _compare(tokens[i], ref, scores)
        assert verdict in ("equal", "tie"), f"row {i}: {verdict}"
        if verdict == "equal":
            assert texts[i] == planner.tokenizer.decode(ref, skip_special_tokens=True)
        verdicts[verdict] = verdicts.get(verdict, 0) + 1
    return verdicts


def test_batched_answers_equal_one_at_a_time(planner):
    """One padded batch of prompts of different lengths, whose answers end at different steps,
    gives transformers' one-at-a-time tokens (ties under 1e-4 counted and reported)."""
    reqs = [stage1_request(planner.images, s) for s in INSTRUCTIONS]
    lengths = {len(planner.encode(*planner.stage1_conversation(r))["input_ids"][0]) for r in reqs}
    assert len(lengths) >= 4  # prompts of (at least) four lengths: real left padding
    v1 = _check_batch(planner, reqs, 1, planner.stage1_batch)
    answers = planner.last_call["text"]
    assert len({len(t) for t in planner.last_call["token_ids"]}) > 1  # rows stopped early
    for text in answers:
        parse_stage1(text)
    planner.reuse_stage1_cache = False
    try:
        reqs2 = [stage2_request(planner.images, r, a) for r, a in zip(reqs, answers, strict=True)]
        v2 = _check_batch(planner, reqs2, 2, planner.stage2_batch)
    finally:
        planner.reuse_stage1_cache = True
    print(f"stage 1 {v1}, stage 2 {v2}")  # the ties count (pytest -s shows it)


def test_stage2_from_stage1_cache_gives_the_same_answer(planner):
    """Stage 2 started from stage 1's keys and values answers what a full re-encoding answers,
    one at a time and in a batch, and encodes only what follows stage 1's answer."""
    reqs = [stage1_request(planner.images, s) for s in INSTRUCTIONS[:4]]
    full = []
    planner.reuse_stage1_cache = False
    try:
        answers = planner.stage1_batch([SessionRequest.of(f"s{i}", r) for i, r in enumerate(reqs)])
        reqs2 = [stage2_request(planner.images, r, a) for r, a in zip(reqs, answers, strict=True)]
        full = planner.stage2_batch([SessionRequest.of(f"s{i}", r) for i, r in enumerate(reqs2)])
        assert planner.last_call["reused_tokens"] == 0
    finally:
        planner.reuse_stage1_cache = True
    planner.stage1_batch([SessionRequest.of(f"s{i}", r) for i, r in enumerate(reqs)])
    reused = planner.stage2_batch([SessionRequest.of(f"s{i}", r) for i, r in enumerate(reqs2)])
    assert reused == full
    stage1_tokens = [
        len(planner.encode(*planner.stage1_conversation(r))["input_ids"][0]) for r in reqs
    ]
    assert planner.last_call["reused_tokens"] >= sum(stage1_tokens)
    # one at a time (session ""), and a stage 2 of another stage 1 is not served from the cache
    planner.stage1(reqs[0])
    assert planner.stage2(reqs2[0]) == full[0] and planner.last_call["reused_tokens"] > 0
    planner.stage1(reqs[1])
    assert planner.stage2(reqs2[0]) == full[0] and planner.last_call["reused_tokens"] == 0


def test_forced_tokens_skip_model_steps_not_answers(planner):
    """Appending grammar-forced tokens without a step of their own gives the same answers with
    fewer forwards: one request saves exactly one forward per forced token."""
    reqs = [stage1_request(planner.images, s) for s in INSTRUCTIONS[:3]]
    batch = [
        SessionRequest.of(f"f{i}", stage2_request(planner.images, r, "↓"))
        for i, r in enumerate(reqs)
    ]

    def run(calls, force: bool):
        planner.force_tokens = force
        try:
            texts = planner.stage2_batch(calls)
        finally:
            planner.force_tokens = True
        return texts, planner.last_call["forwards"], planner.last_call["forced_tokens"]

    forced, forwards, n_forced = run(batch, True)
    stepped, forwards_stepped, none = run(batch, False)
    assert forced == stepped and n_forced > 0 and none == 0
    assert forwards < forwards_stepped
    one, forwards, n_forced = run(batch[:1], True)
    assert one == forced[:1] and forwards == run(batch[:1], False)[1] - n_forced


class _Echo:
    """A planner without a batch form (answers depend on the request)."""

    name = "echo"

    def stage1(self, request):
        return "STOP" if "stop" in request.instruction else "↓"

    def stage2(self, request):
        return f"[0.{len(request.stage1.instruction):03d},0.500]"


def test_planners_without_a_batch_form_are_wrapped():
    from traj_vln_mj.planners.vlm import VlmPlanner

    echo = _Echo()
    wrapped = batched(echo)
    assert isinstance(wrapped, SequentialBatch) and not has_batch_form(echo)
    assert wrapped.name == "echo"
    assert batched(wrapped) is wrapped  # already has one
    assert has_batch_form(VlmPlanner.__new__(VlmPlanner))  # constructed without a model
    reqs = [
        stage1_request(ImageConfig(history_count=1, history_size=(8, 8)), s) for s in INSTRUCTIONS
    ]
    calls = [SessionRequest.of(f"e{i}", r) for i, r in enumerate(reqs)]
    assert wrapped.stage1_batch(calls) == [echo.stage1(r) for r in reqs]
    reqs2 = [stage2_request(ImageConfig(down_size=(8, 8)), r) for r in reqs]
    calls2 = [SessionRequest.of(f"e{i}", r) for i, r in enumerate(reqs2)]
    assert [c.call_index for c in calls2] == [r.call_index for r in reqs]
    assert wrapped.stage2_batch(calls2) == [echo.stage2(r) for r in reqs2]


def _points(n: int, seed: int = 0) -> np.ndarray:
    """``n`` normalized points with 3 significant digits on both formats (0.100 .. 0.999)."""
    return np.random.default_rng(seed).uniform(0.1, 0.999, (n, 2))


@pytest.mark.parametrize(
    "fmt, tokens, forced",
    [({"scale": 1.0, "decimals": 3}, 104, 33), ({"scale": 1000, "decimals": 0}, 72, 17)],
)
def test_forced_tokens_of_8_points_under_the_qwen_tokenizer(tmp_path_factory, fmt, tokens, forced):
    """The real Qwen tokenizer: 8 points take 104 tokens at 3 decimals and 72 on the integer
    grid; the grammar forces the opening bracket and, per point, the decimal points, the comma
    and the closing bracket (3 decimals: 1 + 8 * 4 = 33) or the comma and the bracket after a
    3-digit number (the grid: 1 + 8 * 2 = 17; only 100 could still grow, to 1000)."""
    tok = load_tokenizer(tmp_path_factory, "qwen")
    eos = tok.convert_tokens_to_ids("<|im_end|>")
    grammar = TrajectoryGrammar(max_points=16, **fmt)
    constraint = TokenConstraint(grammar, token_bytes(tok), [eos])
    text = format_trajectory(_points(8), **fmt)
    ids = tok.encode(text, add_special_tokens=False)
    assert len(ids) == tokens
    found = forced_positions(constraint, ids)
    assert len(found) == forced, [tok.decode([ids[i]]) for i in found]
    assert {tok.decode([ids[i]]) for i in found} <= {"[", ".", ",", "]"}


def test_stage1_cache_leaves_and_returns_through_the_server_hook(planner):
    """The planner server keeps stage 1's cache between the two HTTP calls: the VLM hands it
    out (``pop_stage1_cache``, sized in bytes), keeps none itself, and a stage 2 given it back
    answers as one that re-encodes, reusing stage 1's tokens."""
    from traj_vln_mj.planners.session_cache import KeepsStage1Cache

    assert isinstance(planner, KeepsStage1Cache)
    req = stage1_request(planner.images, INSTRUCTIONS[0])
    answer = planner.stage1_batch([SessionRequest.of("robot-1", req)])[0]
    req2 = stage2_request(planner.images, req, answer)
    cache = planner.pop_stage1_cache("robot-1")
    assert cache is not None and cache.nbytes > 0 and cache.call_index == req.call_index
    assert planner.pop_stage1_cache("robot-1") is None  # the server holds it now
    cold = planner.stage2_batch([SessionRequest.of("robot-1", req2)])
    assert planner.last_call["reused_tokens"] == 0
    planner.stage1_batch([SessionRequest.of("robot-1", req)])
    cache = planner.pop_stage1_cache("robot-1")
    planner.put_stage1_cache("robot-1", cache)
    assert planner.stage2_batch([SessionRequest.of("robot-1", req2)]) == cold
    assert planner.last_call["reused_tokens"] > 0
