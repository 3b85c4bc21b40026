"""A Traj-VLN planner on transformers: a local Qwen3-VL or Qwen2.5-VL checkpoint (+ optional LoRA).

``VlmPlanner(spec, **options)`` with ``spec`` a checkpoint directory (``config.json`` inside; the
paper's defaults are used), a policy card ``.toml`` or a card name in ``policies/`` (see
:mod:`traj_vln_mj.planners.card`). ``options`` override card fields (``device``, ``dtype``,
``adapter``, ``checkpoint``, ``max_new_tokens_stage2``, ...); unknown ones raise
:class:`~traj_vln_mj.errors.ConfigError` listing the valid ones.

Loading (:func:`load_vlm`): the architecture comes from ``config.json`` (``model_type`` /
``architectures``: ``Qwen3VLForConditionalGeneration`` or ``Qwen2_5_VLForConditionalGeneration``);
weights are safetensors only, local files only, no remote code; a missing file is a
:class:`~traj_vln_mj.errors.PlannerError` naming it. CUDA bfloat16 when a GPU is present, CPU
float32 otherwise (the card or the options may say otherwise). An adapter directory (PEFT LoRA) is
loaded on top and merged.

No torchvision: the processor is built with the PIL image backend (``Qwen2VLImageProcessorPil``)
on any install, and the video processor that the Qwen-VL processors require is the real one when it
can be imported (it needs torchvision for Qwen2.5-VL) or a placeholder that refuses videos (the
planner never sends videos). See :func:`load_processor`.

Each call renders the paper's conversation (:mod:`traj_vln_mj.planners.chat`) with
``processor.apply_chat_template`` and decodes greedily under the answer grammar
(:mod:`traj_vln_mj.planners.constrained`) with :func:`traj_vln_mj.planners.decoding.decode`: one
left-padded loop on the KV cache for a whole batch (``stage1_batch`` / ``stage2_batch``; ``stage1``
/ ``stage2`` are batches of one), tokens the grammar forces appended without a model step of their
own (``force_tokens``). Stage 2 renders stage 1's conversation with its answer and the down-looking
image, and starts from the KV cache stage 1 left when that stage 1 was answered here for the same
session (``reuse_stage1_cache``; checked by call index, instruction and image pixels, and only the
tokens the two prompts share are reused): a client or server that sends any stage 2 still gets the
same answer, from a full encoding. torch and transformers are imported inside functions: importing
this module is cheap.

Three things are settled when a planner loads (:meth:`VlmPlanner.run_config` reports them and the
recorder saves them in ``episode.json`` under ``config.planner``):

- token budgets: ``max_new_tokens_stage*`` ``"auto"`` becomes the tokens of the longest answer
  under the checkpoint's tokenizer plus the end token (:func:`resolve_token_budget`; the paper's
  16 points at 3 decimals: 208 + 1 under the Qwen tokenizers); an explicit budget below that is a
  :class:`~traj_vln_mj.errors.ConfigError` saying what it needs;
- decoding: one explicit greedy :class:`transformers.GenerationConfig` per stage
  (:func:`greedy_generation_config`), which also replaces the model's own, so the checkpoint's
  ``generation_config.json`` (Qwen's ship sampling on: temperature, top_p, top_k) neither merges
  in nor makes transformers warn;
- image sizes: :attr:`VlmPlanner.images` carries the processor's ``min_pixels`` / ``max_pixels``
  (:func:`processor_pixel_limits`), so ``images.model_size`` is the size the model receives after
  the processor's resize (Qwen3-VL upscales anything under 256 x 256 pixels).
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from traj_vln_mj.errors import ConfigError, PlannerError, UnknownNameError
from traj_vln_mj.planners.base import (
    ExecutionMode,
    ImageConfig,
    SessionRequest,
    Stage1Request,
    Stage2Request,
)
from traj_vln_mj.planners.card import (
    BACKBONES,
    PolicyCard,
    card_for_checkpoint,
    load_card,
)
from traj_vln_mj.planners.chat import stage1_messages, stage2_messages
from traj_vln_mj.planners.constrained import (
    Stage1Grammar,
    TokenConstraint,
    TrajectoryGrammar,
    answer_token_budget,
    token_bytes,
)
from traj_vln_mj.planners.decoding import RowInput, RowPrefix, decode
from traj_vln_mj.planners.session_cache import Stage1Cache

#: config.json ``model_type`` -> (backbone key, model class name, processor class name).
SUPPORTED_MODEL_TYPES: dict[str, tuple[str, str, str]] = {
    "qwen3_vl": ("qwen3vl", "Qwen3VLForConditionalGeneration", "Qwen3VLProcessor"),
    "qwen2_5_vl": ("qwen25vl", "Qwen2_5_VLForConditionalGeneration", "Qwen2_5_VLProcessor"),
}
_ARCH_TO_TYPE = {v[1]: k for k, v in SUPPORTED_MODEL_TYPES.items()}
_VIDEO_PROCESSORS = {
    "qwen3vl": ("transformers.models.qwen3_vl.video_processing_qwen3_vl", "Qwen3VLVideoProcessor"),
    "qwen25vl": ("transformers.models.qwen2_vl.video_processing_qwen2_vl", "Qwen2VLVideoProcessor"),
}


def resolve_card(spec: str | Path, **options: Any) -> PolicyCard:
    """The card a spec names (checkpoint dir, ``.toml`` or card name), with ``options`` applied."""
    path = Path(str(spec)).expanduser()
    if path.is_dir():
        card = card_for_checkpoint(path)
    elif path.suffix == ".toml" or not path.exists():
        card = load_card(str(spec))
    else:
        raise ConfigError(
            f"planner spec {spec!r} is a file but not a policy card; give a checkpoint directory "
            "(with config.json), a .toml card or a card name in policies/"
        )
    if options:
        valid = {f.name for f in fields(PolicyCard)} - {"source"}
        unknown = sorted(set(options) - valid)
        if unknown:
            raise ConfigError(
                f"unknown VLM planner option(s) {', '.join(unknown)}; "
                f"valid: {', '.join(sorted(valid))}"
            )
        card = card.with_overrides(**options)
    return card


def read_model_config(checkpoint: Path) -> tuple[str, dict[str, Any]]:
    """``(model_type, config dict)`` of a checkpoint, checked against the supported backbones."""
    cfg_path = checkpoint / "config.json"
    if not checkpoint.is_dir():
        raise PlannerError(f"checkpoint directory {checkpoint} does not exist")
    if not cfg_path.is_file():
        raise PlannerError(f"checkpoint file {cfg_path} is missing (config.json)")
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise PlannerError(f"checkpoint file {cfg_path} is not valid JSON: {exc}") from exc
    model_type = cfg.get("model_type")
    if model_type not in SUPPORTED_MODEL_TYPES:
        for arch in cfg.get("architectures") or []:
            if arch in _ARCH_TO_TYPE:
                model_type = _ARCH_TO_TYPE[arch]
                break
    if model_type not in SUPPORTED_MODEL_TYPES:
        name = str(model_type or (cfg.get("architectures") or ["?"])[0])
        raise UnknownNameError(
            "checkpoint architecture",
            name,
            [f"{k} ({v[1]})" for k, v in SUPPORTED_MODEL_TYPES.items()],
        )
    return model_type, cfg


def check_checkpoint_files(checkpoint: Path) -> None:
    """Raise :class:`PlannerError` naming the first missing file a checkpoint needs."""
    index = checkpoint / "model.safetensors.index.json"
    if index.is_file():
        try:
            shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise PlannerError(f"checkpoint file {index} is unreadable: {exc}") from exc
        for shard in shards:
            if not (checkpoint / shard).is_file():
                raise PlannerError(
                    f"checkpoint file {checkpoint / shard} is missing (listed in {index.name})"
                )
    elif not (checkpoint / "model.safetensors").is_file():
        bins = sorted(p.name for p in checkpoint.glob("*.bin"))
        hint = (
            (
                f"; found {', '.join(bins)}: only safetensors weights are loaded (convert them "
                "with save_pretrained(safe_serialization=True))"
            )
            if bins
            else ""
        )
        raise PlannerError(
            f"checkpoint file {checkpoint / 'model.safetensors'} is missing (nor "
            f"model.safetensors.index.json){hint}"
        )
    if not (checkpoint / "preprocessor_config.json").is_file() and not _nested_image_processor(
        checkpoint
    ):
        raise PlannerError(
            f"checkpoint file {checkpoint / 'preprocessor_config.json'} is missing "
            "(the image processor config)"
        )
    if not (checkpoint / "tokenizer.json").is_file() and not (
        (checkpoint / "vocab.json").is_file() and (checkpoint / "merges.txt").is_file()
    ):
        raise PlannerError(
            f"checkpoint file {checkpoint / 'tokenizer.json'} is missing (nor "
            "vocab.json + merges.txt)"
        )
    has_template = (checkpoint / "chat_template.jinja").is_file() or (
        checkpoint / "chat_template.json"
    ).is_file()
    if not has_template:
        tok_cfg = checkpoint / "tokenizer_config.json"
        try:
            has_template = tok_cfg.is_file() and "chat_template" in json.loads(tok_cfg.read_text())
        except (OSError, json.JSONDecodeError):
            has_template = False
    if not has_template:
        raise PlannerError(
            f"checkpoint file {checkpoint / 'chat_template.jinja'} is missing (nor "
            "chat_template.json, nor a chat_template in tokenizer_config.json)"
        )


def _nested_image_processor(checkpoint: Path) -> bool:
    """True if processor_config.json holds an ``image_processor`` section (transformers 5)."""
    path = checkpoint / "processor_config.json"
    try:
        return path.is_file() and "image_processor" in json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False


def _ensure_video_mixin_exported() -> None:
    """Let ProcessorMixin's class check find ``VideoProcessorMixin`` without torchvision.

    transformers exports ``VideoProcessorMixin`` at top level only when torchvision is installed,
    and ``ProcessorMixin.check_argument_for_proper_class`` looks it up there; the class itself
    lives in ``transformers.video_processing_utils`` and imports fine. With torchvision this is a
    no-op.
    """
    import transformers
    from transformers import video_processing_utils

    if not hasattr(transformers, "VideoProcessorMixin"):
        transformers.VideoProcessorMixin = video_processing_utils.VideoProcessorMixin


def _images_only_video_processor(patch_size: int, merge_size: int, temporal_patch_size: int) -> Any:
    """A video processor placeholder for installs where the real one needs torchvision."""
    from transformers.video_processing_utils import BaseVideoProcessor

    class ImagesOnlyVideoProcessor(BaseVideoProcessor):
        """Stands in for the Qwen-VL video processor; refuses videos (they need torchvision)."""

        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            raise PlannerError("this planner processes images only; videos need torchvision")

    return ImagesOnlyVideoProcessor(
        patch_size=patch_size, merge_size=merge_size, temporal_patch_size=temporal_patch_size
    )


def load_processor(checkpoint: Path, backbone: str) -> Any:
    """The checkpoint's processor with the PIL image backend (works with or without torchvision)."""
    import importlib

    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    _ensure_video_mixin_exported()
    try:
        image_processor = Qwen2VLImageProcessorPil.from_pretrained(
            str(checkpoint), local_files_only=True
        )
    except (OSError, ValueError) as exc:
        raise PlannerError(f"cannot read the image processor of {checkpoint}: {exc}") from exc
    module, cls_name = _VIDEO_PROCESSORS[backbone]
    video_cfg = checkpoint / "video_preprocessor_config.json"
    try:
        video_cls = getattr(importlib.import_module(module), cls_name)
        if video_cfg.is_file():
            video_processor = video_cls.from_pretrained(str(checkpoint), local_files_only=True)
        else:
            video_processor = video_cls(
                patch_size=image_processor.patch_size,
                merge_size=image_processor.merge_size,
                temporal_patch_size=image_processor.temporal_patch_size,
            )
    except ImportError:
        video_processor = _images_only_video_processor(
            image_processor.patch_size,
            image_processor.merge_size,
            image_processor.temporal_patch_size,
        )
    model_type = next(k for k, v in SUPPORTED_MODEL_TYPES.items() if v[0] == backbone)
    processor_cls = getattr(
        importlib.import_module("transformers"), SUPPORTED_MODEL_TYPES[model_type][2]
    )
    try:
        return processor_cls.from_pretrained(
            str(checkpoint),
            image_processor=image_processor,
            video_processor=video_processor,
            local_files_only=True,
            trust_remote_code=False,
        )
    except (OSError, ValueError, TypeError) as exc:
        raise PlannerError(f"cannot load the processor of {checkpoint}: {exc}") from exc


def resolve_device_dtype(device: str, dtype: str) -> tuple[str, Any]:
    """``auto`` -> CUDA bf16 when available, else CPU fp32. Raises if CUDA is asked but absent."""
    import torch

    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PlannerError(
            f"device {device!r} was asked for but CUDA is not available; "
            'use device = "cpu" or "auto"'
        )
    if dtype == "auto":
        dtype = "bfloat16" if device.startswith("cuda") else "float32"
    return device, getattr(torch, dtype)


def check_adapter_files(adapter: Path) -> None:
    """Raise :class:`PlannerError` naming a missing PEFT adapter file."""
    if not adapter.is_dir():
        raise PlannerError(f"adapter directory {adapter} does not exist")
    if not (adapter / "adapter_config.json").is_file():
        raise PlannerError(f"adapter file {adapter / 'adapter_config.json'} is missing")
    if not (adapter / "adapter_model.safetensors").is_file():
        bins = sorted(p.name for p in adapter.glob("*.bin"))
        hint = f"; found {', '.join(bins)}: only safetensors adapters are loaded" if bins else ""
        raise PlannerError(f"adapter file {adapter / 'adapter_model.safetensors'} is missing{hint}")


@dataclass(frozen=True)
class LoadedVlm:
    """What :func:`load_vlm` returns."""

    model: Any
    processor: Any
    backbone: str
    model_type: str
    device: str
    dtype: Any


def load_vlm(card: PolicyCard, *, merge_adapter: bool = True, trainable: bool = False) -> LoadedVlm:
    """Load the card's checkpoint (+ adapter) and processor. See the module doc."""
    checkpoint = card.checkpoint
    model_type, _ = read_model_config(checkpoint)
    backbone, model_cls_name, _ = SUPPORTED_MODEL_TYPES[model_type]
    if card.backbone is not None and card.backbone != backbone:
        raise ConfigError(
            f"card {card.source or card.name} says backbone {card.backbone!r} "
            f"({BACKBONES[card.backbone]}) but {checkpoint / 'config.json'} is {model_type!r}"
        )
    check_checkpoint_files(checkpoint)
    if card.adapter is not None:
        check_adapter_files(card.adapter)
    device, dtype = resolve_device_dtype(card.device, card.dtype)

    import transformers

    processor = load_processor(checkpoint, backbone)
    model_cls = getattr(transformers, model_cls_name)
    try:
        model = model_cls.from_pretrained(
            str(checkpoint),
            dtype=dtype,
            use_safetensors=True,
            local_files_only=True,
            trust_remote_code=False,
        )
    except (OSError, ValueError) as exc:
        raise PlannerError(f"cannot load the model weights of {checkpoint}: {exc}") from exc
    if card.adapter is not None:
        from peft import PeftModel

        try:
            model = PeftModel.from_pretrained(model, str(card.adapter), is_trainable=trainable)
        except (OSError, ValueError, KeyError, RuntimeError) as exc:
            raise PlannerError(f"cannot load the LoRA adapter {card.adapter}: {exc}") from exc
        if merge_adapter and not trainable:
            model = model.merge_and_unload()
    model = model.to(device)
    if not trainable:
        model.eval()
    return LoadedVlm(model, processor, backbone, model_type, device, dtype)


def to_pil(image: np.ndarray, what: str) -> Any:
    """An RGB uint8 (H, W, 3) array as a PIL image; PlannerError otherwise."""
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise PlannerError(
            f"{what} image must be an RGB uint8 (H, W, 3) array, got {arr.dtype} {arr.shape}"
        )
    return Image.fromarray(np.ascontiguousarray(arr), mode="RGB")


def processor_pixel_limits(image_processor: Any) -> dict[str, int | None]:
    """``{"min_pixels", "max_pixels"}`` of a Qwen-VL image processor (None where it has none).

    transformers 5 keeps them in ``size`` as ``shortest_edge`` / ``longest_edge`` (pixel COUNTS,
    despite the names; a checkpoint's ``min_pixels`` / ``max_pixels`` keys are read into them).
    """
    size = getattr(image_processor, "size", None)
    out: dict[str, int | None] = {}
    for key, edge in (("min_pixels", "shortest_edge"), ("max_pixels", "longest_edge")):
        value = size.get(edge) if isinstance(size, dict) else getattr(size, edge, None)
        if value is None:
            value = getattr(image_processor, key, None)
        out[key] = int(value) if value else None
    return out


def resolve_token_budget(
    card: PolicyCard, key: str, grammar: Any, tokenizer: Any, what: str
) -> tuple[int, int]:
    """``(budget, needed)`` for the card field ``key`` (``max_new_tokens_stage1|2``).

    ``needed`` is :func:`~traj_vln_mj.planners.constrained.answer_token_budget` (the longest
    answer's tokens + 1 end token); the budget is that when the card says ``"auto"`` (None), else
    the card's value, refused with a :class:`ConfigError` if smaller. ``what`` names the longest
    answer in the message.
    """

    needed, _ = answer_token_budget(grammar, tokenizer)
    value = getattr(card, key)
    if value is None:
        return needed, needed
    if value < needed:
        where = f" in {card.source}" if card.source else ""
        raise ConfigError(
            f"output.{key} = {value}{where} is too small: the longest answer ({what}) takes "
            f"{needed - 1} tokens + 1 end token under the tokenizer of {card.checkpoint}; "
            f'set it to at least {needed} or "auto"'
        )
    return int(value), needed


def greedy_generation_config(
    eos_ids: list[int], pad_id: int, max_new_tokens: int | None = None
) -> Any:
    """Greedy decoding stated in full: no sampling and no sampling parameters (one beam)."""
    from transformers import GenerationConfig

    return GenerationConfig(
        do_sample=False,
        num_beams=1,
        max_new_tokens=max_new_tokens,
        eos_token_id=list(eos_ids),
        pad_token_id=int(pad_id),
    )


def eos_token_ids(tokenizer: Any, model: Any = None) -> list[int]:
    """End tokens of a Qwen chat answer: ``<|im_end|>``, ``<|endoftext|>`` and the model's EOS."""
    ids: set[int] = set()
    for tok in ("<|im_end|>", "<|endoftext|>"):
        idx = tokenizer.convert_tokens_to_ids(tok)
        if isinstance(idx, int) and idx != tokenizer.unk_token_id and idx >= 0:
            ids.add(idx)
    if tokenizer.eos_token_id is not None:
        ids.add(int(tokenizer.eos_token_id))
    gen_eos = getattr(getattr(model, "generation_config", None), "eos_token_id", None)
    if isinstance(gen_eos, int):
        ids.add(gen_eos)
    elif isinstance(gen_eos, list | tuple):
        ids.update(int(i) for i in gen_eos)
    return sorted(ids)


class VlmPlanner:
    """A Traj-VLN checkpoint as a :class:`~traj_vln_mj.planners.base.Planner`. See the module doc.

    ``last_call`` holds the figures of the latest call (a batch: summed over its rows):
    ``stage``, ``batch``, ``prompt_tokens``, ``reused_tokens`` (from stage 1's cache),
    ``new_tokens``, ``forced_tokens``, ``forwards`` (model steps), ``seconds`` (the whole call),
    its split ``preprocess_s`` (processor), ``prefill_s`` (first forward), ``decode_s``,
    ``grammar_s``, and ``text`` (a list for a batch) and ``token_ids`` (per row).
    ``max_new_tokens`` maps each stage (1, 2) to the token budget in force; ``generation`` to its
    greedy ``GenerationConfig`` (recorded; the decoding loop follows the same settings).
    """

    #: Once set, the running call ends at its next decoding step (the planner server sets it on
    #: ``--timeout-s``; :mod:`traj_vln_mj.planners.cancel`).
    cancel: threading.Event | None = None
    #: Append grammar-forced tokens without a model step of their own (same answers).
    force_tokens: bool = True
    #: Stage 2 starts from stage 1's KV cache instead of re-encoding the conversation.
    reuse_stage1_cache: bool = True
    #: Sessions whose latest stage-1 cache is kept (least recently answered dropped first).
    prefix_cache_size: int = 64

    def __init__(self, spec: str, **options: Any) -> None:
        card = resolve_card(spec, **options)
        self._setup(card, load_vlm(card))

    @classmethod
    def from_loaded(cls, card: PolicyCard, loaded: LoadedVlm) -> VlmPlanner:
        """A planner around an already loaded model + processor (benchmarks, training loops)."""
        planner = cls.__new__(cls)
        planner._setup(card, loaded)
        return planner

    def _setup(self, card: PolicyCard, loaded: LoadedVlm) -> None:
        self.card = card
        self.loaded = loaded
        self.model = self.loaded.model
        self.processor = self.loaded.processor
        self.tokenizer = self.processor.tokenizer
        ip = self.processor.image_processor
        self.name = self.card.name
        self.coord_scale = float(self.card.coord_scale)
        self.execution = ExecutionMode.TRAJECTORY
        self.images = ImageConfig(
            history_count=self.card.history_count,
            history_size=self.card.history_size,
            current_size=self.card.current_size,
            down_size=self.card.down_size,
            patch_multiple=int(ip.patch_size) * int(ip.merge_size),
            **processor_pixel_limits(ip),
        )
        self.eos_ids = eos_token_ids(self.tokenizer, self.model)
        pad = self.tokenizer.pad_token_id
        self.pad_id = int(pad) if pad is not None else self.eos_ids[0]
        stage1_grammar = Stage1Grammar(self.card.max_turn_steps)
        stage2_grammar = TrajectoryGrammar(
            scale=self.card.coord_scale,
            decimals=self.card.decimals,
            max_points=self.card.max_points,
        )
        budget1, need1 = resolve_token_budget(
            card,
            "max_new_tokens_stage1",
            stage1_grammar,
            self.tokenizer,
            f"{card.max_turn_steps} arrows",
        )
        budget2, need2 = resolve_token_budget(
            card,
            "max_new_tokens_stage2",
            stage2_grammar,
            self.tokenizer,
            f"{card.max_points} points at {card.decimals} decimals",
        )
        self.max_new_tokens = {1: budget1, 2: budget2}
        self.generation = {
            stage: greedy_generation_config(self.eos_ids, self.pad_id, budget)
            for stage, budget in self.max_new_tokens.items()
        }
        # the checkpoint's generation_config.json (sampling on for Qwen's) would fill every field
        # the planner's config leaves unset: replace it with the same greedy settings
        base = self.model.get_base_model() if hasattr(self.model, "get_base_model") else self.model
        base.generation_config = greedy_generation_config(self.eos_ids, self.pad_id)
        vocab = token_bytes(self.tokenizer)
        self._stage1_constraint = TokenConstraint(stage1_grammar, vocab, self.eos_ids)
        self._stage2_constraint = TokenConstraint(stage2_grammar, vocab, self.eos_ids)
        self._run_config = {
            "name": self.name,
            "card": None if card.source is None else str(card.source),
            "checkpoint": str(card.checkpoint),
            "adapter": None if card.adapter is None else str(card.adapter),
            "model_type": loaded.model_type,
            "device": str(loaded.device),
            "dtype": str(loaded.dtype).removeprefix("torch."),
            "decoding": {"do_sample": False, "num_beams": 1, "constrained": card.constrained},
            "max_new_tokens": {"stage1": budget1, "stage2": budget2},
            "answer_tokens_needed": {"stage1": need1, "stage2": need2},
            "images": {
                "sent": {
                    "history": self.images.rounded(self.images.history_size),
                    "current": self.images.rounded(self.images.current_size),
                    "down": self.images.rounded(self.images.down_size),
                },
                "received": self.images.model_sizes(),
                "min_pixels": self.images.min_pixels,
                "max_pixels": self.images.max_pixels,
            },
        }
        self.instruction = ""
        self.last_call: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._prefixes: OrderedDict[str, tuple[int, bytes, Any]] = OrderedDict()

    def run_config(self) -> dict[str, Any]:
        """What a run records about this planner (settled at load; see the module doc).

        Image sizes are (width, height): ``sent`` is what the loop resizes to
        (``images.rounded``), ``received`` what the model gets after the processor
        (``images.model_size``).
        """
        return dict(self._run_config)

    # -- the conversation ------------------------------------------------------------------
    def stage1_conversation(self, request: Stage1Request) -> tuple[list[dict[str, Any]], list[Any]]:
        """The stage-1 messages and the images in the order they appear."""
        history = [to_pil(h, f"history[{i}]") for i, h in enumerate(request.history)]
        messages = stage1_messages(self.card, request.instruction, len(history))
        return messages, [*history, to_pil(request.current, "current")]

    def stage2_conversation(self, request: Stage2Request) -> tuple[list[dict[str, Any]], list[Any]]:
        """Stage 1's messages + its answer + the down-looking turn, and all images in order."""
        s1 = request.stage1
        history = [to_pil(h, f"history[{i}]") for i, h in enumerate(s1.history)]
        messages = stage2_messages(
            self.card, s1.instruction, len(history), request.stage1_answer.strip()
        )
        return messages, [*history, to_pil(s1.current, "current"), to_pil(request.down, "down")]

    def render(self, messages: list[dict[str, Any]]) -> str:
        """The prompt text of ``messages`` through the checkpoint's chat template."""
        return self.processor.apply_chat_template(
            messages, tokenize=False, add_generation_prompt=True
        )

    def encode(self, messages: list[dict[str, Any]], images: list[Any]) -> Any:
        """Processor inputs (input_ids with expanded image pads, pixel_values, grid_thw)."""
        text = self.render(messages)
        return self.processor(text=[text], images=images or None, return_tensors="pt")

    # -- decoding --------------------------------------------------------------------------
    def _row(
        self,
        messages: list[dict[str, Any]],
        images: list[Any],
        stage: int,
        prefix: RowPrefix | None = None,
    ) -> Any:
        """One sequence of a batch: the processor's tokens and RoPE positions, after the part of
        ``prefix`` (cached keys and values) that the tokens start with."""

        enc = self.encode(messages, images)
        ids = enc["input_ids"][0].tolist()
        grid = enc.get("image_grid_thw")
        positions, _ = self._rope_model().get_rope_index(
            enc["input_ids"],
            mm_token_type_ids=enc["mm_token_type_ids"],
            image_grid_thw=grid,
            attention_mask=enc["attention_mask"],
        )
        positions = positions[:, 0, :]
        kind = enc["mm_token_type_ids"][0].tolist()
        cut = 0 if prefix is None else _reusable_length(prefix.ids, ids, kind)
        pixels, grid_kept = _images_from(enc.get("pixel_values"), grid, kind, cut)
        reused = None
        if cut:
            reused = RowPrefix(
                ids=prefix.ids[:cut],
                layers=tuple((k[:, :, :cut], v[:, :, :cut]) for k, v in prefix.layers),
                next_position=int(positions[:, cut].max()),
            )
        return RowInput(
            ids=ids[cut:],
            positions=positions[:, cut:],
            budget=self.max_new_tokens[stage],
            prefix=reused,
            pixel_values=pixels,
            image_grid_thw=grid_kept,
        )

    def _rope_model(self) -> Any:
        """The module whose ``get_rope_index`` gives the multimodal RoPE positions."""
        base = self.model.get_base_model() if hasattr(self.model, "get_base_model") else self.model
        return base.model

    def _decode(self, rows: list[Any], stage: int, *, keep_cache: bool) -> Any:
        constraint = self._stage1_constraint if stage == 1 else self._stage2_constraint
        return decode(
            self.model,
            rows,
            constraint=constraint,
            constrained=self.card.constrained,
            eos_ids=self.eos_ids,
            pad_id=self.pad_id,
            dtype=self.loaded.dtype,
            device=self.loaded.device,
            force=self.force_tokens,
            keep_cache=keep_cache,
            cancel=self.cancel,
        )

    def _answer(self, calls: list[tuple[str, Any]], stage: int) -> list[str]:
        """Answers of ``(session, request)`` pairs of one stage, in one batch."""
        with self._lock:
            t0 = time.perf_counter()
            rows = []
            for session, request in calls:
                if stage == 1:
                    rows.append(self._row(*self.stage1_conversation(request), 1))
                else:
                    prefix = self._take_prefix(session, request.stage1)
                    rows.append(self._row(*self.stage2_conversation(request), 2, prefix))
            preprocess = time.perf_counter() - t0
            keep = stage == 1 and self.reuse_stage1_cache
            result = self._decode(rows, stage, keep_cache=keep)
            seconds = time.perf_counter() - t0
            if keep:
                for (session, request), prefix in zip(calls, result.prefixes, strict=True):
                    self._store_prefix(session, request, prefix)
        texts = [self.tokenizer.decode(t, skip_special_tokens=True) for t in result.tokens]
        st = result.stats
        self.last_call = {
            "stage": stage,
            "batch": len(calls),
            "prompt_tokens": sum(st.prompt_tokens),
            "reused_tokens": sum(st.reused_tokens),
            "new_tokens": st.new_tokens,
            "forced_tokens": st.forced,
            "forwards": st.forwards,
            "seconds": seconds,
            "preprocess_s": preprocess,
            "prefill_s": st.prefill_s,
            "decode_s": st.decode_s,
            "grammar_s": st.grammar_s,
            "text": texts[0] if len(texts) == 1 else texts,
            "token_ids": result.tokens,
        }
        return texts

    # -- stage 1's cache, reused by stage 2 ------------------------------------------------
    def _store_prefix(self, session: str, request: Stage1Request, prefix: Any) -> None:
        self._prefixes.pop(session, None)
        self._prefixes[session] = (request.call_index, _stage1_digest(request), prefix)
        while len(self._prefixes) > self.prefix_cache_size:
            self._prefixes.popitem(last=False)

    def _take_prefix(self, session: str, stage1: Stage1Request) -> Any:
        """The cache stage 1 of this session left, if it was this very request (same call, same
        instruction and images); else None (stage 2 then encodes everything)."""
        entry = self._prefixes.pop(session, None)
        if entry is None or not self.reuse_stage1_cache:
            return None
        call_index, digest, prefix = entry
        if call_index != stage1.call_index or digest != _stage1_digest(stage1):
            return None
        return prefix

    # -- the Planner protocol --------------------------------------------------------------
    def pop_stage1_cache(self, session: str) -> Stage1Cache | None:
        """Take the KV cache the last stage 1 of ``session`` left out of the planner, for the
        planner server to keep between the two HTTP calls (:mod:`traj_vln_mj.planners.
        session_cache`: its bounds, ages and ``/reset`` then govern it); None when there is none."""
        entry = self._prefixes.pop(session, None)
        if entry is None:
            return None
        call_index, digest, prefix = entry
        layers = getattr(prefix, "layers", ())
        nbytes = sum(t.numel() * t.element_size() for pair in layers for t in pair)
        return Stage1Cache(call_index=call_index, value=(digest, prefix), nbytes=int(nbytes))

    def put_stage1_cache(self, session: str, cache: Stage1Cache) -> None:
        """Give ``session``'s stage-1 cache back before its stage 2 (used only when it is that
        very stage 1's: same call, instruction and images, as an in-process cache)."""
        digest, prefix = cache.value
        self._prefixes.pop(session, None)
        self._prefixes[session] = (cache.call_index, digest, prefix)
        while len(self._prefixes) > self.prefix_cache_size:
            self._prefixes.popitem(last=False)

    def reset(self, instruction: str) -> None:
        """Start an episode (the planner is stateless between calls)."""
        self.instruction = instruction

    def stage1(self, request: Stage1Request) -> str:
        """STOP, ↓ or a run of arrows (constrained greedy decoding; raw text)."""
        return self._answer([("", request)], 1)[0]

    def stage2(self, request: Stage2Request) -> str:
        """A pixel trajectory ``[u,v] ...`` (constrained greedy decoding; raw text)."""
        return self._answer([("", request)], 2)[0]

    def stage1_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`stage1` of every request, in one padded batch (answers in request order)."""
        return self._answer([(r.session, r.request) for r in requests], 1) if requests else []

    def stage2_batch(self, requests: Sequence[SessionRequest]) -> list[str]:
        """:meth:`stage2` of every request, in one padded batch; each session's stage-1 cache is
        reused when its stage 1 was answered by this planner."""
        return self._answer([(r.session, r.request) for r in requests], 2) if requests else []

    def close(self) -> None:
        """Drop the model (and free CUDA memory)."""
        self.model = None
        self.loaded = None  # type: ignore[assignment]
        try:
            import torch

            if torch.cuda.is_available():
                torch.cuda.empty_cache()
        except ImportError:  # pragma: no cover
            pass


def _stage1_digest(request: Stage1Request) -> bytes:
    """A digest of what a stage-1 prompt is made of (instruction and image pixels)."""
    h = hashlib.blake2b(request.instruction.encode(), digest_size=16)
    for image in (*request.history, request.current):
        arr = np.ascontiguousarray(image)
        h.update(repr(arr.shape).encode())
        h.update(arr.data)
    return h.digest()


def _reusable_length(cached: Sequence[int], ids: Sequence[int], kind: Sequence[int]) -> int:
    """How many leading tokens of ``ids`` a cache of ``cached`` tokens can stand for: their common
    prefix, cut back to the start of an image it would split (``kind`` nonzero: image tokens),
    leaving at least one token to encode."""
    n = 0
    limit = min(len(cached), len(ids) - 1)
    while n < limit and cached[n] == ids[n]:
        n += 1
    while 0 < n < len(ids) and kind[n] and kind[n - 1]:
        n -= 1
    return n


def _images_from(pixels: Any, grid: Any, kind: Sequence[int], cut: int) -> tuple[Any, Any]:
    """``(pixel_values, image_grid_thw)`` of the images whose tokens start at or after ``cut``."""
    if grid is None or pixels is None:
        return None, None
    starts = [i for i, k in enumerate(kind) if k and (i == 0 or not kind[i - 1])]
    patches = [int(t) * int(h) * int(w) for t, h, w in grid.tolist()]
    first = next((j for j, s in enumerate(starts) if s >= cut), len(starts))
    if first == len(starts):
        return None, None
    return pixels[sum(patches[:first]) :], grid[first:]
