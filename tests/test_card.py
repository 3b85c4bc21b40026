"""Policy cards: shipped cards parse; errors name the key and what is valid."""

from __future__ import annotations

import pytest

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.planners.card import (
    PolicyCard,
    card_from_dict,
    card_names,
    load_card,
    split_prompt,
)


def test_shipped_cards(monkeypatch, tmp_path):
    assert {"qwen3vl_8b_trajvln", "qwen25vl_7b_lora"} <= set(card_names())
    monkeypatch.setenv("TRAJVLN_QWEN3VL_8B", str(tmp_path / "q3"))
    monkeypatch.setenv("TRAJVLN_QWEN25VL_7B_BASE", str(tmp_path / "base"))
    monkeypatch.setenv("TRAJVLN_QWEN25VL_7B_LORA", str(tmp_path / "lora"))
    flagship = load_card("qwen3vl_8b_trajvln")
    assert flagship.backbone == "qwen3vl" and flagship.adapter is None
    assert flagship.history_count == 8 and flagship.history_size == (392, 392)
    assert flagship.current_size == flagship.down_size == (640, 480)
    assert flagship.checkpoint == (tmp_path / "q3").resolve()
    ablation = load_card("qwen25vl_7b_lora")
    assert ablation.backbone == "qwen25vl" and ablation.adapter == (tmp_path / "lora").resolve()


def test_unset_env_var_is_explained(monkeypatch):
    monkeypatch.delenv("TRAJVLN_QWEN3VL_8B", raising=False)
    with pytest.raises(ConfigError, match="TRAJVLN_QWEN3VL_8B"):
        load_card("qwen3vl_8b_trajvln")


def test_unknown_keys_list_valid_ones(tmp_path):
    with pytest.raises(ConfigError, match="valid keys: .*checkpoint"):
        card_from_dict({"checkpoint": "x", "chekpoint": "y"})
    with pytest.raises(ConfigError, match=r"images: unknown key .*valid keys: .*history_count"):
        card_from_dict({"checkpoint": "x", "images": {"histroy_count": 3}})
    with pytest.raises(UnknownNameError, match="qwen3vl_8b_trajvln"):
        load_card("no_such_card")


@pytest.mark.parametrize(
    "data, needle",
    [
        ({}, "needs `checkpoint`"),
        ({"checkpoint": "x", "backbone": "llava"}, "qwen3vl"),
        ({"checkpoint": "x", "dtype": "fp8"}, "bfloat16"),
        ({"checkpoint": "x", "device": "tpu"}, "cuda:N"),
        ({"checkpoint": "x", "images": {"history_size": [392]}}, "width, height"),
        ({"checkpoint": "x", "images": {"down_size": [8, 4096]}}, "aspect ratio of at most 200"),
        ({"checkpoint": "x", "output": {"decimals": 9}}, "decimals"),
        ({"checkpoint": "x", "output": {"coord_scale": "1"}}, "number"),
        ({"checkpoint": "x", "prompts": {"stage1": "{instruction} {current}"}}, "{history}"),
        ({"checkpoint": "x", "prompts": {"stage2": "{down} {goal}"}}, "unknown placeholder"),
    ],
)
def test_invalid_values(data, needle):
    with pytest.raises(ConfigError, match=needle.replace("{", r"\{").replace("}", r"\}")):
        card_from_dict(data)


def test_relative_paths_resolve_against_card(tmp_path):
    (tmp_path / "cards").mkdir()
    path = tmp_path / "cards" / "c.toml"
    path.write_text(
        'checkpoint = "../ckpt"\nadapter = "lora"\n[output]\ncoord_scale = 1000\ndecimals = 0\n'
    )
    card = load_card(str(path))
    assert card.checkpoint == (tmp_path / "ckpt").resolve()
    assert card.adapter == (tmp_path / "cards" / "lora").resolve()
    assert card.coord_scale == 1000.0 and card.name == "c"


def test_overrides_and_prompt_split(tmp_path):
    card = PolicyCard(name="x", checkpoint=tmp_path)
    assert card.with_overrides(device="cpu", dtype="float32").device == "cpu"
    with pytest.raises(ConfigError, match="valid"):
        card.with_overrides(devise="cpu")
    pieces = split_prompt("A {instruction} {{x}} {history} B {current}", {"instruction": "go"})
    assert pieces == ["A go {x} ", ("history",), " B ", ("current",)]


def test_token_budgets_auto_or_integer(tmp_path, monkeypatch):
    """ "auto" (the default, None) is derived at load; integers stay; anything else is refused."""
    monkeypatch.setenv("TRAJVLN_QWEN3VL_8B", str(tmp_path / "q3"))
    shipped = load_card("qwen3vl_8b_trajvln")
    assert shipped.max_new_tokens_stage1 is None and shipped.max_new_tokens_stage2 is None
    assert PolicyCard(name="x", checkpoint=tmp_path).max_new_tokens_stage2 is None
    card = card_from_dict({"checkpoint": "x", "output": {"max_new_tokens_stage2": "auto"}})
    assert card.max_new_tokens_stage2 is None
    card = card_from_dict({"checkpoint": "x", "output": {"max_new_tokens_stage2": 300}})
    assert card.max_new_tokens_stage2 == 300
    assert card.with_overrides(max_new_tokens_stage2="auto").max_new_tokens_stage2 is None
    with pytest.raises(ConfigError, match=r'max_new_tokens_stage2 .*integer or "auto"'):
        card_from_dict({"checkpoint": "x", "output": {"max_new_tokens_stage2": "many"}})
    with pytest.raises(ConfigError, match=r"max_new_tokens_stage1 .*\[1, 256\]"):
        card.with_overrides(max_new_tokens_stage1=0)
    with pytest.raises(ConfigError, match=r'max_new_tokens_stage1 .*integer or "auto"'):
        card.with_overrides(max_new_tokens_stage1="lots")
