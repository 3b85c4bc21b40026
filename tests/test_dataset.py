"""Teacher sample export (JSONL + images) and a few LoRA steps of the tiny model on it."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
from tiny_support import tiny_card

from traj_vln_mj.dataset import call_actions, export_samples, main, read_samples
from traj_vln_mj.grammar import parse_stage1, parse_trajectory

# the export drives the loop through world.episode_io(), not run_episode's deprecated scene form
pytestmark = pytest.mark.filterwarnings("error:run_episode:DeprecationWarning")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from traj_vln_mj.planners.card import load_card
    from traj_vln_mj.scene import load_scene

    card_path = tiny_card(tmp_path_factory, "qwen3vl")
    out = tmp_path_factory.mktemp("samples")
    info = export_samples(
        load_scene("plain_room"), out, card=load_card(str(card_path)), max_episodes=1
    )
    return out, info, card_path


def test_layout_and_messages(exported):
    out, info, _ = exported
    samples = read_samples(out)
    assert len(samples) == info["samples"] >= 3
    assert json.loads((out / "dataset_info.json").read_text())["kinds"] == info["kinds"]
    assert info["kinds"]["trajectory"] >= 1 and info["kinds"]["stop"] == 1
    for s in samples:
        assert {"id", "images", "messages", "target", "kind", "instruction"} <= set(s)
        image_items = [
            c["image"]
            for m in s["messages"]
            if isinstance(m["content"], list)
            for c in m["content"]
            if c["type"] == "image"
        ]
        assert image_items == s["images"]
        assert all((out / p).is_file() for p in s["images"])
        roles = [m["role"] for m in s["messages"]]
        assert s["messages"][-1]["content"][0]["text"] == s["target"]
        assert s["instruction"] in s["messages"][0]["content"][0]["text"]
        if s["kind"] == "trajectory":
            assert roles == ["user", "assistant", "user", "assistant"]
            assert s["messages"][1]["content"][0]["text"] == "↓"
            assert s["images"][-1].endswith("_down.png")
            assert len(parse_trajectory(s["target"])) >= 1
        else:
            assert roles == ["user", "assistant"]
            parse_stage1(s["target"])


def test_call_to_actions_mapping():
    def rec(parsed, before=(0, 0, 0), after=(0, 0, 0)):
        return SimpleNamespace(
            stage1_parsed=parsed, pose_before=list(before), pose_after=list(after)
        )

    assert call_actions(rec("Turn(-3)")) == 3
    assert call_actions(rec("Stop")) == 1
    assert call_actions(rec("LookDown", after=(0.5, 0.0, 0))) == 2
    assert call_actions(rec("LookDown", after=(0.01, 0.0, 0))) == 1


def test_every_call_export_has_more_samples(exported, tmp_path):
    _, info, card_path = exported
    assert (
        main(
            [
                "plain_room",
                "--out",
                str(tmp_path),
                "--card",
                str(card_path),
                "--every-actions",
                "0",
                "--max-episodes",
                "1",
            ]
        )
        == 0
    )
    assert len(read_samples(tmp_path)) >= info["samples"]


def test_lora_steps_lower_the_loss(exported, tmp_path):
    from traj_vln_mj.finetune import LoraSettings, encode_sample, train_lora
    from traj_vln_mj.planners.vlm import VlmPlanner

    out, _, card_path = exported
    result = train_lora(
        str(card_path),
        out,
        out_dir=tmp_path / "adapter",
        log=None,
        settings=LoraSettings(steps=16, lr=3e-3, rank=8, alpha=16, dropout=0.0),
    )
    assert result.trainable_params < 0.2 * result.total_params  # LoRA only, vision frozen
    assert result.final_loss < result.initial_loss - 0.05, (result.initial_loss, result.final_loss)
    assert (tmp_path / "adapter" / "adapter_model.safetensors").is_file()
    planner = VlmPlanner(str(card_path), adapter=tmp_path / "adapter")
    sample = next(s for s in read_samples(out) if s["kind"] == "trajectory")
    enc = encode_sample(sample, Path(out), planner.processor)
    trained = planner.tokenizer.decode(enc["input_ids"][0][enc["labels"][0] != -100])
    assert trained == f"↓<|im_end|>{sample['target']}<|im_end|>"  # assistant turns only
    planner.close()
