"""VlmPlanner on tiny random Qwen3-VL / Qwen2.5-VL checkpoints, through the real loading path."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest
from tiny_support import stage1_request, stage2_request, tiny_card, tiny_checkpoint

from traj_vln_mj.errors import ConfigError, PlannerError, PlanParseError, UnknownNameError
from traj_vln_mj.grammar import parse_stage1, parse_trajectory
from traj_vln_mj.planners.constrained import Stage1Grammar, TokenConstraint, TrajectoryGrammar

ARCHES = ["qwen3vl", "qwen25vl"]


@pytest.fixture(scope="module", params=ARCHES)
def planner(request, tmp_path_factory):
    from traj_vln_mj.planners import make_planner

    p = make_planner(str(tiny_card(tmp_path_factory, request.param)))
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
    assert planner.last_call["new_tokens"] <= planner.card.max_new_tokens_stage2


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
    # the history image at the rounded paper-like size gives (h/patch)*(w/patch) patches
    w, h = planner.images.rounded(planner.images.history_size)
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
