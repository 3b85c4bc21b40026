"""VlmPlanner on tiny random Qwen3-VL / Qwen2.5-VL checkpoints, through the real loading path."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys
import warnings

import pytest
from tiny_support import (
    load_tokenizer,
    stage1_request,
    stage2_request,
    tiny_card,
    tiny_checkpoint,
)

from traj_vln_mj.errors import ConfigError, PlannerError, PlanParseError, UnknownNameError
from traj_vln_mj.grammar import parse_stage1, parse_trajectory
from traj_vln_mj.planners.card import PolicyCard
from traj_vln_mj.planners.constrained import (
    Stage1Grammar,
    TokenConstraint,
    TrajectoryGrammar,
    answer_token_budget,
    token_bytes,
)

ARCHES = ["qwen3vl", "qwen25vl"]
#: Current and down-looking size of the fixture's card: under Qwen3-VL's 256x256-pixel minimum.
SMALL = (128, 96)


@pytest.fixture(scope="module", params=ARCHES)
def planner(request, tmp_path_factory):
    from traj_vln_mj.planners import make_planner

    card = tiny_card(tmp_path_factory, request.param, current_size=SMALL, down_size=SMALL)
    p = make_planner(str(card))
    p.arch = request.param
    yield p
    p.close()


def test_import_is_light():
    code = (
        "import sys, traj_vln_mj.planners.vlm, traj_vln_mj.planners.remote, "
        "traj_vln_mj.serve, traj_vln_mj.tiny; "
        "print(sorted(m for m in ('torch', 'transformers', 'peft') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_answers_parse(planner):
    from traj_vln_mj.planners.vlm import VlmPlanner

    assert isinstance(planner, VlmPlanner)
    req = stage1_request(planner.images)
    planner.reset(req.instruction)
    text = planner.stage1(req)
    parse_stage1(text)  # constrained decoding: always parses
    traj = planner.stage2(stage2_request(planner.images, req))
    try:
        pts = parse_trajectory(traj, scale=planner.coord_scale)
        assert pts.shape[1] == 2 and 1 <= len(pts) <= planner.card.max_points
    except PlanParseError:
        pass  # allowed by the contract; the loop records it
    assert planner.last_call["stage"] == 2
    assert planner.last_call["new_tokens"] <= planner.max_new_tokens[2]


def test_patch_multiple_read_from_processor(planner):
    expected = {"qwen3vl": 32, "qwen25vl": 28}[planner.arch]
    ip = planner.processor.image_processor
    assert planner.images.patch_multiple == ip.patch_size * ip.merge_size == expected
    assert type(ip).__name__ == "Qwen2VLImageProcessorPil"


def test_chat_template_and_image_pads(planner):
    req = stage1_request(planner.images)
    messages, images = planner.stage1_conversation(req)
    text = planner.render(messages)
    n_images = planner.images.history_count + 1
    assert text.count("<|image_pad|>") == n_images  # one placeholder per image before expansion
    assert text.count("<|vision_start|>") == n_images
    assert req.instruction in text and text.endswith("<|im_start|>assistant\n")
    inputs = planner.encode(messages, images)
    merge = planner.processor.image_processor.merge_size
    grid = inputs["image_grid_thw"]
    assert grid.shape[0] == n_images
    expected = int(sum(int(t) * int(h) * int(w) for t, h, w in grid.tolist()) // merge**2)
    image_id = planner.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert int((inputs["input_ids"] == image_id).sum()) == expected
    # the history image at the size the model receives gives (h/patch)*(w/patch) patches
    w, h = planner.images.model_size(planner.images.history_size)
    patch = planner.processor.image_processor.patch_size
    assert grid[0].tolist() == [1, h // patch, w // patch]


def test_stage2_reuses_stage1_conversation(planner):
    req = stage1_request(planner.images)
    m1, _ = planner.stage1_conversation(req)
    m2, images2 = planner.stage2_conversation(stage2_request(planner.images, req, "↓"))
    assert m2[: len(m1)] == m1
    assert m2[len(m1)] == {"role": "assistant", "content": [{"type": "text", "text": "↓"}]}
    assert len(images2) == planner.images.history_count + 2
    text = planner.render(m2)
    assert text.startswith(planner.render(m1).removesuffix("<|im_start|>assistant\n"))
    assert "<|im_start|>assistant\n↓<|im_end|>" in text


def test_grammar_automata():
    g1 = Stage1Grammar(3)
    for good in ("STOP", "↓", "←←←", "→"):
        assert g1.complete(g1.step(g1.start(), good.encode()))
    for bad in ("←→", "←←←←", "STOPP", "stop"):
        assert not g1.complete(g1.step(g1.start(), bad.encode()))
    g2 = TrajectoryGrammar(scale=1.0, decimals=3, max_points=2)
    assert g2.complete(g2.step(g2.start(), b"[0.512,0.873] [1.000,0.000]"))
    for bad in (b"[1.001,0.5]", b"[0.5,0.5]", b"[00.100,0.1]", b"[0.1,0.1] [0.1,0.1] [0.1,0.1]"):
        assert not g2.complete(g2.step(g2.start(), bad))
    g3 = TrajectoryGrammar(scale=1000, decimals=0, max_points=4)
    assert g3.complete(g3.step(g3.start(), b"[512,873] [1000,0]"))
    assert g3.step(g3.start(), b"[1001") is None


def test_budget_keeps_answers_complete():
    """With a tight token budget, the constraint still leads to a complete trajectory."""
    vocab = [bytes([b]) for b in range(256)] + [b"0.", b"] [", b"[0."]
    eos = len(vocab)
    vocab.append(None)
    c = TokenConstraint(TrajectoryGrammar(scale=1.0, decimals=3, max_points=8), vocab, [eos])
    budget, out = 14, []
    while len(out) < budget:
        allowed = c.allowed(out, budget - len(out))
        tok = max(allowed)  # adversarial: prefer long multi-byte tokens / anything but EOS
        if tok == eos:
            break
        out.append(tok)
    text = b"".join(vocab[t] for t in out).decode()
    parse_trajectory(text)


PAPER_FORMAT = {"scale": 1.0, "decimals": 3, "max_points": 16}


def _n_tokens(tok, text: str) -> int:
    return len(tok.encode(text, add_special_tokens=False))


@pytest.mark.parametrize("which", ["tiny", "qwen"])
def test_stage2_budget_covers_the_longest_answer(tmp_path_factory, which):
    """16 points at 3 decimals: 13 tokens a point (one per digit), 208 + 1 end token."""
    tok = load_tokenizer(tmp_path_factory, which)
    assert _n_tokens(tok, "[0.123,0.456]") == 13
    assert _n_tokens(tok, "[0.123,0.456] [0.987,0.654]") == 26  # " [" is one token
    grammar = TrajectoryGrammar(**PAPER_FORMAT)
    budget, longest = answer_token_budget(grammar, tok)
    assert budget == 16 * 13 + 1 == 209
    assert all(budget >= _n_tokens(tok, a) + 1 for a in grammar.longest_answers())
    assert len(parse_trajectory(longest)) == 16
    # the integer grid: "1000" is the widest coordinate, 11 tokens a point
    grid = TrajectoryGrammar(scale=1000, decimals=0, max_points=16)
    budget_grid, longest_grid = answer_token_budget(grid, tok)
    assert longest_grid.startswith("[1000,1000] [1000,1000]") and budget_grid == 16 * 11 + 1
    # stage 1: STOP, the arrow and 12 arrows
    budget1, _ = answer_token_budget(Stage1Grammar(12), tok)
    assert budget1 == max(_n_tokens(tok, t) for t in ("STOP", "↓", "←" * 12, "→" * 12)) + 1


@pytest.mark.parametrize("which", ["tiny", "qwen"])
def test_derived_budget_lets_all_points_through(tmp_path_factory, which):
    """Token by token, the constraint allows the longest answer and its end within the derived
    budget; under the old fixed 192 it cuts the answer short (at most 14 points)."""
    tok = load_tokenizer(tmp_path_factory, which)
    grammar = TrajectoryGrammar(**PAPER_FORMAT)
    budget, longest = answer_token_budget(grammar, tok)
    eos = tok.convert_tokens_to_ids("<|im_end|>")
    constraint = TokenConstraint(grammar, token_bytes(tok), [eos])
    ids = [*tok.encode(longest, add_special_tokens=False), eos]

    def fits(max_new_tokens: int) -> bool:  # every token of the answer, its end included
        return len(ids) <= max_new_tokens and all(
            t in constraint.allowed(ids[:i], max_new_tokens - i) for i, t in enumerate(ids)
        )

    assert len(ids) == budget and fits(budget)
    assert not fits(budget - 1)
    # the old fixed budget: the constraint closes the answer after at most 14 points
    cut = next(i for i, t in enumerate(ids) if t not in constraint.allowed(ids[:i], 192 - i))
    assert tok.decode(ids[:cut]).count("]") <= 14


@pytest.mark.parametrize("which", ["tiny", "qwen"])
def test_budget_rule_derives_or_refuses(tmp_path_factory, tmp_path, which):
    from traj_vln_mj.planners.vlm import resolve_token_budget

    tok = load_tokenizer(tmp_path_factory, which)
    card = PolicyCard(name="x", checkpoint=tmp_path)  # the default (paper's) card
    assert card.max_points == 16 and card.max_new_tokens_stage2 is None  # "auto"
    grammar = TrajectoryGrammar(scale=card.coord_scale, decimals=card.decimals, max_points=16)

    def resolve(c):
        return resolve_token_budget(c, "max_new_tokens_stage2", grammar, tok, "16 points")

    assert resolve(card) == (209, 209)
    assert resolve(card.with_overrides(max_new_tokens_stage2=256)) == (256, 209)
    with pytest.raises(ConfigError, match=r"= 192 is too small.*208 tokens \+ 1 end.*least 209"):
        resolve(card.with_overrides(max_new_tokens_stage2=192))


def test_shipped_cards_budgets_hold_their_answers(tmp_path_factory, monkeypatch, tmp_path):
    from traj_vln_mj.planners.card import card_names, load_card
    from traj_vln_mj.planners.vlm import resolve_token_budget

    for var in ("TRAJVLN_QWEN3VL_8B", "TRAJVLN_QWEN25VL_7B_BASE", "TRAJVLN_QWEN25VL_7B_LORA"):
        monkeypatch.setenv(var, str(tmp_path / var))
    tok = load_tokenizer(tmp_path_factory, "tiny")
    for name in card_names():
        card = load_card(name)
        grammar = TrajectoryGrammar(
            scale=card.coord_scale, decimals=card.decimals, max_points=card.max_points
        )
        budget, needed = resolve_token_budget(card, "max_new_tokens_stage2", grammar, tok, "")
        assert budget >= needed == _n_tokens(tok, grammar.longest_answers()[0]) + 1, name


def test_planner_refuses_a_too_small_stage2_budget(tmp_path_factory):
    from traj_vln_mj.planners.vlm import VlmPlanner

    ckpt = tiny_checkpoint(tmp_path_factory, "qwen3vl")
    with pytest.raises(ConfigError, match=r"max_new_tokens_stage2 = 192 .*at least 209"):
        VlmPlanner(str(ckpt), device="cpu", max_new_tokens_stage2=192)


def _transformers_messages(fn):
    """``(fn(), messages)``: what transformers logged at WARNING or above or warned meanwhile
    (its once-only warnings re-armed first, so an earlier test cannot hide one)."""
    from transformers.utils import logging as hf_logging

    hf_logging.warning_once.cache_clear()
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.WARNING)
    handler.emit = records.append
    logger = logging.getLogger("transformers")  # does not propagate to the root logger
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = fn()
    finally:
        logger.removeHandler(handler)
    return out, [r.getMessage() for r in records] + [str(w.message) for w in caught]


def test_greedy_generation_ignores_the_checkpoints_sampling_config(planner):
    """The tiny checkpoint ships the real ones' sampling generation_config.json; decoding is
    greedy, stated in full, deterministic, and transformers does not warn about flags."""
    import torch
    from transformers import GenerationConfig

    saved = json.loads((planner.card.checkpoint / "generation_config.json").read_text())
    assert saved["do_sample"] is True and saved["temperature"] == 0.7 and saved["top_k"] == 20
    req = stage1_request(planner.images)
    req2 = stage2_request(planner.images, req)

    def two_calls():
        torch.manual_seed(0)
        first = planner.stage2(req2)
        torch.manual_seed(1)
        return first, planner.stage2(req2)

    (first, second), messages = _transformers_messages(two_calls)
    assert not [m for m in messages if "generation flags" in m], messages
    assert first == second
    for cfg in planner.generation.values():
        assert cfg.do_sample is False and cfg.num_beams == 1
        assert cfg.temperature is None and cfg.top_p is None and cfg.top_k is None
    assert planner.generation[2].max_new_tokens == planner.max_new_tokens[2]
    # the capture does see the warning when the checkpoint's config merges in (the old code)
    ours = planner.model.generation_config
    planner.model.generation_config = GenerationConfig.from_pretrained(str(planner.card.checkpoint))
    inputs = planner.encode(*planner.stage1_conversation(req))
    try:
        _, messages = _transformers_messages(
            lambda: planner.model.generate(
                **inputs, generation_config=GenerationConfig(do_sample=False, max_new_tokens=1)
            )
        )
    finally:
        planner.model.generation_config = ours
    assert any("generation flags" in m for m in messages), messages


def test_recorded_image_sizes_are_what_the_processor_makes(planner):
    """128x96 is under Qwen3-VL's 256x256-pixel minimum: the processor upscales it, and the size
    the planner reports is the one the processor produced (Qwen2.5-VL's minimum is 56x56)."""
    req = stage1_request(planner.images)
    messages, images = planner.stage2_conversation(stage2_request(planner.images, req))
    grid = planner.encode(messages, images)["image_grid_thw"].tolist()
    patch = planner.processor.image_processor.patch_size
    produced = [(w * patch, h * patch) for _, h, w in grid]
    sizes = planner.run_config()["images"]
    n = planner.images.history_count
    assert produced == [sizes["received"]["history"]] * n + [
        sizes["received"]["current"],
        sizes["received"]["down"],
    ]
    assert sizes["received"] == planner.images.model_sizes()
    assert sizes["sent"]["current"] == planner.images.rounded(SMALL)
    expected = {"qwen3vl": ((320, 224), (256, 256)), "qwen25vl": ((140, 84), (56, 56))}
    assert (sizes["received"]["current"], sizes["received"]["history"]) == expected[planner.arch]
    limits = {"qwen3vl": (256 * 256, 4096 * 4096), "qwen25vl": (56 * 56, 3584 * 3584)}
    assert (sizes["min_pixels"], sizes["max_pixels"]) == limits[planner.arch]


def test_lora_adapter_loads(tmp_path_factory, tmp_path):
    import torch
    from peft import LoraConfig, get_peft_model
    from transformers import Qwen2_5_VLForConditionalGeneration

    from traj_vln_mj.planners.vlm import VlmPlanner

    ckpt = tiny_checkpoint(tmp_path_factory, "qwen25vl")
    base = Qwen2_5_VLForConditionalGeneration.from_pretrained(str(ckpt), use_safetensors=True)
    cfg = LoraConfig(
        r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], init_lora_weights=False
    )
    peft_model = get_peft_model(base, cfg)
    peft_model.save_pretrained(tmp_path / "adapter", safe_serialization=True)
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    card = tiny_card(tmp_path_factory, "qwen25vl", adapter=tmp_path / "adapter")
    p = VlmPlanner(str(card))
    ref = Qwen2_5_VLForConditionalGeneration.from_pretrained(str(ckpt), use_safetensors=True)
    name = next(n for n, _ in ref.named_parameters() if n.endswith("q_proj.weight"))
    merged = dict(p.model.named_parameters())[name]
    assert not torch.allclose(merged, dict(ref.named_parameters())[name])  # adapter merged
    parse_stage1(p.stage1(stage1_request(p.images)))
    p.close()


def _copy(tmp_path_factory, tmp_path, arch="qwen3vl"):
    dst = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint(tmp_path_factory, arch), dst)
    return dst


@pytest.mark.parametrize(
    "remove, needle",
    [
        ("model.safetensors", "model.safetensors"),
        ("config.json", "config.json"),
        ("tokenizer.json", "tokenizer.json"),
        ("chat_template.jinja", "chat_template.jinja"),
    ],
)
def test_missing_file_errors(tmp_path_factory, tmp_path, remove, needle):
    from traj_vln_mj.planners.vlm import VlmPlanner

    ckpt = _copy(tmp_path_factory, tmp_path)
    (ckpt / remove).unlink()
    with pytest.raises(PlannerError, match=needle):
        VlmPlanner(str(ckpt), device="cpu")


def test_missing_preprocessor_and_bin_weights(tmp_path_factory, tmp_path):
    from traj_vln_mj.planners.vlm import VlmPlanner

    ckpt = _copy(tmp_path_factory, tmp_path)
    (ckpt / "preprocessor_config.json").unlink()
    (ckpt / "processor_config.json").unlink()
    with pytest.raises(PlannerError, match="preprocessor_config.json"):
        VlmPlanner(str(ckpt))
    ckpt2 = tmp_path / "bin"
    shutil.copytree(tiny_checkpoint(tmp_path_factory, "qwen3vl"), ckpt2)
    (ckpt2 / "model.safetensors").rename(ckpt2 / "pytorch_model.bin")
    with pytest.raises(PlannerError, match="only safetensors"):
        VlmPlanner(str(ckpt2))


def test_unsupported_architecture_and_bad_options(tmp_path_factory, tmp_path):
    from traj_vln_mj.planners.vlm import VlmPlanner

    ckpt = _copy(tmp_path_factory, tmp_path)
    cfg = json.loads((ckpt / "config.json").read_text())
    cfg["model_type"], cfg["architectures"] = "llava", ["LlavaForConditionalGeneration"]
    (ckpt / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UnknownNameError, match="qwen3_vl.*qwen2_5_vl|qwen2_5_vl.*qwen3_vl"):
        VlmPlanner(str(ckpt))
    with pytest.raises(ConfigError, match="valid: .*device"):
        VlmPlanner(str(tiny_checkpoint(tmp_path_factory, "qwen3vl")), temperature=0.7)
    with pytest.raises(ConfigError, match="backbone"):
        VlmPlanner(str(tiny_checkpoint(tmp_path_factory, "qwen3vl")), backbone="qwen25vl")


def test_missing_adapter_files(tmp_path_factory, tmp_path):
    from traj_vln_mj.planners.vlm import VlmPlanner

    (tmp_path / "adapter").mkdir()
    with pytest.raises(PlannerError, match="adapter_config.json"):
        VlmPlanner(str(tiny_checkpoint(tmp_path_factory, "qwen3vl")), adapter=tmp_path / "adapter")


def test_cli_episode_with_the_tiny_checkpoint(tmp_path_factory, tmp_path):
    """The user's command with a policy card: a random model's episode ends cleanly, recorded."""
    from traj_vln_mj.run import main

    card = tiny_card(tmp_path_factory, "qwen3vl")
    out = tmp_path / "run"
    rc = main(
        [
            "plain_room",
            "--episode",
            "plain_1",
            "--planner",
            str(card),
            "--max-calls",
            "3",
            "--out",
            str(out),
            "--no-video",
        ]
    )
    episode = json.loads((out / "episode.json").read_text())
    assert rc == {"stop": 0, "max_calls": 3, "stuck": 4, "parse_failure": 5}[episode["termination"]]
    assert episode["planner"] and 1 <= len(episode["calls"]) <= 3
    assert episode["termination"] in ("stop", "max_calls", "parse_failure", "stuck")
    for call in episode["calls"]:
        parse_stage1(call["stage1_text"])
    assert (out / "metrics.json").exists()
    # the run config says what the model received: the processor's own sizes, not the card's
    from PIL import Image

    from traj_vln_mj.planners.vlm import load_processor

    recorded = episode["config"]["planner"]
    assert recorded["max_new_tokens"] == {"stage1": 7, "stage2": 2 * 13 + 1}
    assert recorded["decoding"]["do_sample"] is False
    ip = load_processor(tiny_checkpoint(tmp_path_factory, "qwen3vl"), "qwen3vl").image_processor
    for key, (w, h) in recorded["images"]["sent"].items():
        grid = ip(images=[Image.new("RGB", (w, h))], return_tensors="np")["image_grid_thw"]
        _, gh, gw = grid[0].tolist()
        assert recorded["image_sizes"][key] == [gw * ip.patch_size, gh * ip.patch_size], key
    assert recorded["image_sizes"]["current"] == [320, 224]  # the card's 96x64, upscaled
