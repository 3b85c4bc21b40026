"""The tiny checkpoint writer: real classes, real special tokens, config constraints."""

from __future__ import annotations

import json
import math

import pytest
from tiny_support import tiny_checkpoint

from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.tiny import SPECIAL_TOKENS, main, write_tiny_card, write_tiny_checkpoint


@pytest.mark.parametrize("arch", ["qwen3vl", "qwen25vl"])
def test_files_and_config(tmp_path_factory, arch):
    ckpt = tiny_checkpoint(tmp_path_factory, arch)
    for name in (
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "tokenizer_config.json",
        "chat_template.jinja",
        "preprocessor_config.json",
        "video_preprocessor_config.json",
    ):
        assert (ckpt / name).is_file(), name
    cfg = json.loads((ckpt / "config.json").read_text())
    text, vision = cfg["text_config"], cfg["vision_config"]
    assert vision["out_hidden_size"] == text["hidden_size"]
    assert text["num_hidden_layers"] <= 2 and vision["depth"] <= 2
    head_dim = text.get("head_dim", text["hidden_size"] // text["num_attention_heads"])
    assert sum(text["rope_parameters"]["mrope_section"]) == head_dim // 2
    if arch == "qwen3vl":
        assert cfg["model_type"] == "qwen3_vl"
        assert (
            math.isqrt(vision["num_position_embeddings"]) ** 2 == vision["num_position_embeddings"]
        )
        assert all(0 <= i < vision["depth"] for i in vision["deepstack_visual_indexes"])
    else:
        assert cfg["model_type"] == "qwen2_5_vl"
    assert (ckpt / "model.safetensors").stat().st_size < 5_000_000


def test_tokenizer_special_tokens_and_plan_text(tmp_path_factory):
    from transformers import AutoTokenizer

    ckpt = tiny_checkpoint(tmp_path_factory, "qwen3vl")
    tok = AutoTokenizer.from_pretrained(str(ckpt), local_files_only=True)
    assert type(tok).__name__ == "Qwen2Tokenizer"
    cfg = json.loads((ckpt / "config.json").read_text())
    ids = {t: tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
    assert len(set(ids.values())) == len(SPECIAL_TOKENS)
    assert ids["<|image_pad|>"] == cfg["image_token_id"]
    assert ids["<|vision_start|>"] == cfg["vision_start_token_id"]
    assert cfg["text_config"]["vocab_size"] >= len(tok)
    for text in ("[0.512,0.873] [0.498,0.702]", "STOP", "↓", "←←←", "→→"):
        assert tok.decode(tok(text)["input_ids"]) == text
    # special tokens stay single tokens inside text
    enc = tok("<|im_start|>user\nhi<|im_end|>")["input_ids"]
    assert enc[0] == ids["<|im_start|>"] and enc[-1] == ids["<|im_end|>"]


def test_cli_and_card(tmp_path):
    from traj_vln_mj.planners.card import load_card

    argv = [str(tmp_path / "ck"), "--arch", "qwen25vl", "--card", str(tmp_path / "c.toml")]
    assert main(argv) == 0
    card = load_card(str(tmp_path / "c.toml"))
    assert card.checkpoint == (tmp_path / "ck").resolve() and card.backbone == "qwen25vl"
    assert card.device == "cpu"
    other = write_tiny_card(tmp_path / "d.toml", tmp_path / "ck", "qwen25vl", history_count=1)
    assert load_card(str(other)).history_count == 1


def test_unknown_arch(tmp_path):
    with pytest.raises(UnknownNameError, match="qwen25vl"):
        write_tiny_checkpoint(tmp_path, "llava")
