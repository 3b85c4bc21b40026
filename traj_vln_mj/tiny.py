"""Tiny random-weight Qwen3-VL / Qwen2.5-VL checkpoints for tests and demos (no download).

``python -m traj_vln_mj.tiny OUT_DIR --arch qwen3vl|qwen25vl [--card]`` writes, with
``save_pretrained``, a checkpoint directory that loads through exactly the code that loads a real
one (:class:`traj_vln_mj.planners.vlm.VlmPlanner`):

- ``config.json`` + ``model.safetensors``: the real architecture class with 2 text layers, 2 vision
  blocks and hidden sizes of a few dozen (random weights: its answers are arbitrary);
- a byte-level BPE tokenizer trained offline with the ``tokenizers`` library on a small corpus of
  plan text (digits, brackets, ``←→↓``, ``STOP``) and instructions, saved as the real
  ``Qwen2Tokenizer`` with the real special tokens (``<|im_start|>``, ``<|im_end|>``,
  ``<|vision_start|>``, ``<|image_pad|>``, ...);
- ``preprocessor_config.json`` / ``video_preprocessor_config.json`` / ``chat_template.jinja``: the
  processor (PIL image backend; the patch size, merge size, pixel limits and normalization of the
  real backbone, so the image side multiple is 32 for Qwen3-VL and 28 for Qwen2.5-VL and Qwen3-VL
  upscales images under 256 x 256 pixels) and a Qwen-style chat template;
- ``generation_config.json``: the real checkpoints' sampling settings (``do_sample`` true,
  temperature 0.7, top_p 0.8, top_k 20), which the planner must override with greedy decoding.

The tokenizer splits text with Qwen's own pre-tokenizer regex, so, as under the real tokenizer,
every digit is one token and a point ``[0.123,0.456]`` costs 13 tokens.

Everything here is heavy (torch, transformers) and imported inside the functions.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_text
from traj_vln_mj.errors import UnknownNameError
from traj_vln_mj.planners.vlm import (
    _VIDEO_PROCESSORS,
    _ensure_video_mixin_exported,
    _images_only_video_processor,
)

if TYPE_CHECKING:  # transformers is heavy: imported where it is used
    from transformers import PretrainedConfig, PreTrainedModel

#: The special tokens of the real Qwen2.5-VL / Qwen3-VL tokenizers, in their real order.
SPECIAL_TOKENS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

#: A Qwen-style chat template: string or list content, images as vision_start/image_pad/vision_end.
CHAT_TEMPLATE = (
    "{%- for message in messages %}"
    "{{- '<|im_start|>' + message['role'] + '\\n' }}"
    "{%- if message['content'] is string %}{{- message['content'] }}"
    "{%- else %}{%- for item in message['content'] %}"
    "{%- if item['type'] == 'image' or 'image' in item %}"
    "{{- '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{%- elif item['type'] == 'video' or 'video' in item %}"
    "{{- '<|vision_start|><|video_pad|><|vision_end|>' }}"
    "{%- elif 'text' in item %}{{- item['text'] }}"
    "{%- endif %}{%- endfor %}{%- endif %}"
    "{{- '<|im_end|>\\n' }}"
    "{%- endfor %}"
    "{%- if add_generation_prompt %}{{- '<|im_start|>assistant\\n' }}{%- endif %}"
)

#: Image processor settings of the real checkpoints' ``preprocessor_config.json``: pixel-count
#: limits (``size`` shortest/longest edge) and normalization. Qwen3-VL-8B-Instruct: 256x256 to
#: 4096x4096 pixels, mean/std 0.5; Qwen2.5-VL-7B-Instruct: 56x56 to 3584x3584, the CLIP values.
IMAGE_PROCESSOR_SETTINGS: dict[str, dict[str, Any]] = {
    "qwen3vl": {
        "size": {"shortest_edge": 65536, "longest_edge": 16777216},
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
    },
    "qwen25vl": {
        "size": {"shortest_edge": 3136, "longest_edge": 12845056},
        "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
    },
}

#: Sampling settings of the real checkpoints' ``generation_config.json`` (both backbones).
SAMPLING_GENERATION = {"do_sample": True, "temperature": 0.7, "top_p": 0.8, "top_k": 20}

ARCHES: dict[str, str] = {
    "qwen3vl": "Qwen3-VL (patch 16, merge 2: sides multiple of 32)",
    "qwen25vl": "Qwen2.5-VL (patch 14, merge 2: sides multiple of 28)",
}

_CORPUS_LINES: tuple[str, ...] = (
    "STOP",
    "↓",
    "←",
    "→",
    "←←",
    "→→→",
    "[0.512,0.873] [0.498,0.702] [0.467,0.551]",
    "[512,873] [498,702] [467,551] [1000,0] [0,1000]",
    "0 1 2 3 4 5 6 7 8 9 0.0 1.0 0.125 0.250 0.500 0.750 0.999",
    "You are a navigation assistant for a humanoid robot.",
    "Instruction: walk past the sofa and stop at the door of the kitchen.",
    "Instruction: go through the hallway, turn left and wait by the table.",
    "History frames: current view: answer STOP, look down, or turn left or right.",
    "This is the down-looking view. Draw the trajectory as [u,v] points from near to far.",
    "system user assistant",
)


def _train_tokenizer(vocab_size: int = 640) -> Any:
    """A byte-level BPE trained on plan text, wrapped as the real ``Qwen2Tokenizer``."""
    from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer
    from transformers.models.qwen2.tokenization_qwen2 import PRETOKENIZE_REGEX

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(Regex(PRETOKENIZE_REGEX), behavior="isolated", invert=False),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
        special_tokens=[],
    )
    tok.train_from_iterator(list(_CORPUS_LINES) * 4, trainer=trainer)
    state = json.loads(tok.to_str())["model"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ", 1)) for m in state["merges"]]
    qtok = Qwen2Tokenizer(
        vocab=state["vocab"],
        # transformers annotates merges as str | list[str] and unk_token as str; the tokenizers BPE
        # takes (a, b) pairs, and None is Qwen2's "no unknown token"
        merges=merges,  # type: ignore[arg-type]
        unk_token=None,  # type: ignore[arg-type]
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
    )
    from tokenizers import AddedToken

    qtok.add_special_tokens(
        {"additional_special_tokens": [AddedToken(t, special=True) for t in SPECIAL_TOKENS]}
    )
    return qtok


def _configs(arch: str, tokenizer: Any) -> Any:
    """The tiny model config of ``arch`` with the tokenizer's special token ids."""
    ids = {
        "image_token_id": tokenizer.convert_tokens_to_ids("<|image_pad|>"),
        "video_token_id": tokenizer.convert_tokens_to_ids("<|video_pad|>"),
        "vision_start_token_id": tokenizer.convert_tokens_to_ids("<|vision_start|>"),
        "vision_end_token_id": tokenizer.convert_tokens_to_ids("<|vision_end|>"),
    }
    eos = tokenizer.convert_tokens_to_ids("<|im_end|>")
    pad = tokenizer.convert_tokens_to_ids("<|endoftext|>")
    vocab = len(tokenizer)
    hidden, heads, head_dim = 64, 4, 16
    text = {
        "vocab_size": vocab,
        "hidden_size": hidden,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": heads,
        "num_key_value_heads": 2,
        "max_position_embeddings": 4096,
        "pad_token_id": pad,
        # mrope sections (temporal, height, width) sum to head_dim / 2
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": 10000.0,
            "mrope_section": [4, 2, 2],
        },
    }
    if arch == "qwen3vl":
        from transformers import Qwen3VLConfig

        text["head_dim"] = head_dim
        text["rope_parameters"]["mrope_interleaved"] = True
        vision = {
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "out_hidden_size": hidden,  # = text hidden size
            "num_position_embeddings": 64,  # a perfect square (8 x 8 grid, interpolated)
            "deepstack_visual_indexes": [1],  # within depth
        }
        cfg: PretrainedConfig = Qwen3VLConfig(text_config=text, vision_config=vision, **ids)
    elif arch == "qwen25vl":
        from transformers import Qwen2_5_VLConfig

        text["bos_token_id"] = pad
        text["eos_token_id"] = eos
        vision = {
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 112,
            "fullatt_block_indexes": [1],
            "out_hidden_size": hidden,
        }
        cfg = Qwen2_5_VLConfig(text_config=text, vision_config=vision, **ids)
    else:
        raise UnknownNameError("tiny architecture", arch, [f"{k} ({v})" for k, v in ARCHES.items()])
    return cfg, eos, pad


def _processor(arch: str, tokenizer: Any) -> Any:
    """The processor of ``arch`` built without torchvision (PIL image backend)."""
    import importlib

    from transformers import Qwen2_5_VLProcessor, Qwen3VLProcessor
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    _ensure_video_mixin_exported()
    patch = 16 if arch == "qwen3vl" else 14
    image_processor = Qwen2VLImageProcessorPil(
        patch_size=patch, merge_size=2, temporal_patch_size=2, **IMAGE_PROCESSOR_SETTINGS[arch]
    )
    module, name = _VIDEO_PROCESSORS[arch]
    try:
        video = getattr(importlib.import_module(module), name)(
            patch_size=patch, merge_size=2, temporal_patch_size=2
        )
    except ImportError:  # Qwen2VLVideoProcessor needs torchvision
        video = _images_only_video_processor(patch, 2, 2)
    cls = Qwen3VLProcessor if arch == "qwen3vl" else Qwen2_5_VLProcessor
    return cls(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=video,
        chat_template=CHAT_TEMPLATE,
    )


def _save_processor(processor: Any, out: Path, arch: str) -> None:
    """Save the processor like Hub checkpoints: also preprocessor_config.json and the video one."""
    processor.save_pretrained(out)
    processor.image_processor.save_pretrained(out)  # preprocessor_config.json
    real_video = "Qwen3VLVideoProcessor" if arch == "qwen3vl" else "Qwen2VLVideoProcessor"
    video = processor.video_processor.to_dict()
    video["video_processor_type"] = real_video
    atomic_write_text(out / "video_preprocessor_config.json", json.dumps(video, indent=2) + "\n")
    path = out / "processor_config.json"
    if path.is_file():
        data = json.loads(path.read_text(encoding="utf-8"))
        if isinstance(data.get("video_processor"), dict):
            data["video_processor"]["video_processor_type"] = real_video
        atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def write_tiny_checkpoint(path: str | Path, arch: str = "qwen3vl", *, seed: int = 0) -> Path:
    """Write a tiny random-weight checkpoint of ``arch`` (``qwen3vl`` | ``qwen25vl``) to ``path``.

    Returns the checkpoint directory. Deterministic for a given ``seed``.
    """
    if arch not in ARCHES:
        raise UnknownNameError("tiny architecture", arch, [f"{k} ({v})" for k, v in ARCHES.items()])
    import torch
    from transformers import GenerationConfig

    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tokenizer = _train_tokenizer()
    cfg, eos, pad = _configs(arch, tokenizer)
    torch.manual_seed(seed)
    Model: type[PreTrainedModel]
    if arch == "qwen3vl":
        from transformers import Qwen3VLForConditionalGeneration as Model
    else:
        from transformers import Qwen2_5_VLForConditionalGeneration as Model
    model = Model(cfg).eval()
    model.generation_config = GenerationConfig(
        eos_token_id=[eos, pad], pad_token_id=pad, bos_token_id=pad, **SAMPLING_GENERATION
    )
    model.save_pretrained(out, safe_serialization=True)
    _save_processor(_processor(arch, tokenizer), out, arch)
    return out


def write_tiny_card(
    card_path: str | Path,
    checkpoint: str | Path,
    arch: str = "qwen3vl",
    *,
    adapter: str | Path | None = None,
    history_count: int = 2,
    history_size: tuple[int, int] = (64, 64),
    current_size: tuple[int, int] = (96, 64),
    down_size: tuple[int, int] = (96, 64),
    max_points: int = 2,
    max_new_tokens_stage2: int | None = None,
) -> Path:
    """Write a policy card for a tiny checkpoint (small images and 2 points so CPU tests stay fast;
    the processor upscales the images to its minimum pixel count). Token budgets are ``"auto"``
    unless ``max_new_tokens_stage2`` is given."""
    card = Path(card_path)
    card.parent.mkdir(parents=True, exist_ok=True)
    backbone = "qwen3vl" if arch == "qwen3vl" else "qwen25vl"
    lines = [
        f'name = "tiny-{arch}"',
        f'checkpoint = "{Path(checkpoint).resolve().as_posix()}"',
    ]
    if adapter is not None:
        lines.append(f'adapter = "{Path(adapter).resolve().as_posix()}"')
    lines += [
        f'backbone = "{backbone}"',
        'dtype = "float32"',
        'device = "cpu"',
        "",
        "[images]",
        f"history_count = {history_count}",
        f"history_size = [{history_size[0]}, {history_size[1]}]",
        f"current_size = [{current_size[0]}, {current_size[1]}]",
        f"down_size = [{down_size[0]}, {down_size[1]}]",
        "",
        "[output]",
        "coord_scale = 1.0",
        "decimals = 3",
        'max_new_tokens_stage1 = "auto"',
        "max_new_tokens_stage2 = "
        + ('"auto"' if max_new_tokens_stage2 is None else str(max_new_tokens_stage2)),
        f"max_points = {max_points}",
        "",
    ]
    atomic_write_text(card, "\n".join(lines))
    return card


@dataclass(frozen=True, kw_only=True)
class TinyArgs:
    """Write a tiny random VLM checkpoint (and optionally its policy card)."""

    out_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="OUT_DIR")]
    """Checkpoint directory to write."""
    arch: Literal["qwen25vl", "qwen3vl"] = "qwen3vl"
    """Architecture of the checkpoint."""
    seed: int = 0
    card: str | None = None
    """Also write a policy card (.toml) pointing at the checkpoint."""


def execute(args: TinyArgs) -> int:
    """Write the checkpoint (and card) the arguments name; print their paths."""
    out = write_tiny_checkpoint(args.out_dir, args.arch, seed=args.seed)
    print(f"checkpoint: {out}")
    if args.card:
        print(f"card: {write_tiny_card(args.card, out, args.arch)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m traj_vln_mj.tiny OUT_DIR --arch qwen3vl|qwen25vl [--card CARD.toml]``."""
    return cli.run(
        TinyArgs, execute, argv, prog="python -m traj_vln_mj.tiny", signals=cli.Signals.RAISE
    )


if __name__ == "__main__":
    sys.exit(main())
