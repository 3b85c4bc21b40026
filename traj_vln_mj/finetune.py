"""LoRA fine-tuning (PEFT) of a Qwen-VL planner on exported samples.

``python -m traj_vln_mj.finetune MODEL DATA_DIR --out ADAPTER_DIR [--steps 100 --rank 32]``

``MODEL`` is any VLM planner spec (checkpoint directory, card ``.toml`` or card name), loaded by
exactly the code that loads it for inference (:func:`traj_vln_mj.planners.vlm.load_vlm`);
``DATA_DIR`` is a folder written by ``python -m traj_vln_mj.dataset``. As in the paper's ablation
the LoRA adapters go on the LLM only (attention and MLP projections of ``language_model``; rank 32
by default) and the vision encoder stays frozen. Each sample's conversation is rendered with the
checkpoint's chat template and its images go through the processor, as at inference; the loss
covers the assistant turns only (``↓`` and the trajectory, or the turns, or ``STOP``, each with its
``<|im_end|>``). The adapter is saved with ``save_pretrained`` (safetensors): give it to a card's
``adapter`` field or ``--planner ... adapter=DIR``.

On a GPU use ``--device cuda --dtype bfloat16``; the same code runs on CPU with a tiny model.
"""

from __future__ import annotations

import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import tyro

from traj_vln_mj import cli
from traj_vln_mj.dataset import read_samples
from traj_vln_mj.errors import ConfigError
from traj_vln_mj.planners.vlm import load_vlm, resolve_card

#: LoRA targets: the LLM's projections (the vision tower's modules live under ``visual``).
LLM_LORA_TARGETS = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)"
IGNORE_INDEX = -100


@dataclass(frozen=True, kw_only=True)
class LoraSettings:
    """Training settings (defaults: the paper's ablation rank; small steps for smoke runs)."""

    steps: int = 100
    lr: float = 1e-4
    rank: int = 32
    alpha: int = 64
    dropout: float = 0.05
    grad_accum: int = 1
    weight_decay: float = 0.0
    max_grad_norm: float = 1.0
    seed: int = 0
    target_modules: str = LLM_LORA_TARGETS

    def __post_init__(self) -> None:
        for key in ("steps", "rank", "alpha", "grad_accum"):
            if getattr(self, key) < 1:
                raise ConfigError(f"LoRA setting {key} must be >= 1, got {getattr(self, key)}")
        if not self.lr > 0 or not 0 <= self.dropout < 1:
            raise ConfigError(
                f"LoRA lr must be > 0 and dropout in [0, 1), got {self.lr}, {self.dropout}"
            )


@dataclass
class TrainResult:
    """What :func:`train_lora` returns."""

    losses: list[float]
    adapter_dir: Path | None
    trainable_params: int
    total_params: int
    seconds: float
    samples: int
    #: mean loss over all samples before / after training (no dropout)
    initial_loss: float = float("nan")
    final_loss: float = float("nan")
    extra: dict[str, Any] = field(default_factory=dict)


def assistant_labels(input_ids: Any, tokenizer: Any) -> Any:
    """Labels = ``input_ids`` on the assistant turns (header excluded, ``<|im_end|>`` included),
    ``IGNORE_INDEX`` elsewhere. ``input_ids``: (1, L) tensor."""
    import torch

    ids = input_ids[0].tolist()
    im_start = tokenizer.convert_tokens_to_ids("<|im_start|>")
    im_end = tokenizer.convert_tokens_to_ids("<|im_end|>")
    header = tokenizer("assistant\n", add_special_tokens=False)["input_ids"]
    labels = torch.full_like(input_ids, IGNORE_INDEX)
    i = 0
    while i < len(ids):
        if ids[i] == im_start and ids[i + 1 : i + 1 + len(header)] == header:
            start = i + 1 + len(header)
            end = start
            while end < len(ids) and ids[end] != im_end:
                end += 1
            stop = min(end + 1, len(ids))
            labels[0, start:stop] = input_ids[0, start:stop]
            i = stop
        else:
            i += 1
    return labels


def encode_sample(sample: dict[str, Any], folder: Path, processor: Any) -> Any:
    """Processor inputs + labels of one exported sample (images loaded from ``folder``)."""
    from PIL import Image

    images = []
    messages = []
    for msg in sample["messages"]:
        content = msg["content"]
        if isinstance(content, str):
            messages.append(msg)
            continue
        items = []
        for item in content:
            if item.get("type") == "image":
                path = folder / item["image"]
                if not path.is_file():
                    raise ConfigError(f"sample {sample.get('id')}: image {path} is missing")
                with Image.open(path) as img:
                    images.append(img.convert("RGB"))
                items.append({"type": "image"})
            else:
                items.append(item)
        messages.append({"role": msg["role"], "content": items})
    text = processor.apply_chat_template(messages, tokenize=False, add_generation_prompt=False)
    inputs = processor(text=[text], images=images or None, return_tensors="pt")
    inputs["labels"] = assistant_labels(inputs["input_ids"], processor.tokenizer)
    return inputs


def train_lora(
    model_spec: str,
    data_dir: str | Path,
    *,
    out_dir: str | Path | None = None,
    settings: LoraSettings | None = None,
    max_samples: int | None = None,
    log: Callable[[str], None] | None = print,
    **model_options: Any,
) -> TrainResult:
    """LoRA-train ``model_spec`` on the samples of ``data_dir``; see the module doc."""
    import torch

    settings = settings or LoraSettings()
    folder = Path(data_dir)
    samples = _samples(folder, max_samples)
    random.seed(settings.seed)
    torch.manual_seed(settings.seed)
    card = resolve_card(model_spec, **model_options)
    trainee = _trainee(card, settings)
    if log:
        n, total = trainee.trainable_params, trainee.total_params
        log(f"trainable: {n} of {total} parameters ({100 * n / total:.2f} %)")
    encoded = [encode_sample(s, folder, trainee.loaded.processor) for s in samples]
    initial = _mean_loss(trainee, encoded)
    t0 = time.perf_counter()
    losses = _train_steps(trainee, encoded, settings, log)
    seconds = time.perf_counter() - t0
    final = _mean_loss(trainee, encoded)
    if log:
        log(f"mean loss over the samples: {initial:.4f} -> {final:.4f}")
    adapter_dir = None
    if out_dir is not None:
        adapter_dir = Path(out_dir)
        trainee.model.save_pretrained(adapter_dir, safe_serialization=True)
    return TrainResult(
        losses=losses,
        adapter_dir=adapter_dir,
        trainable_params=trainee.trainable_params,
        total_params=trainee.total_params,
        seconds=seconds,
        samples=len(samples),
        initial_loss=initial,
        final_loss=final,
    )


class _Trainee(NamedTuple):
    """The model being trained (LoRA-wrapped), what loaded it (processor, device, dtype), its
    trainable parameters and the parameter counts."""

    model: Any
    loaded: Any
    trainable: list[Any]
    trainable_params: int
    total_params: int


def _samples(folder: Path, max_samples: int | None) -> list[dict[str, Any]]:
    """The exported samples of ``folder`` (at most ``max_samples``); refused when none."""
    samples = read_samples(folder)
    if max_samples is not None:
        samples = samples[:max_samples]
    if not samples:
        raise ConfigError(f"{folder / 'samples.jsonl'} has no samples")
    return samples


def _trainee(card: Any, settings: LoraSettings) -> _Trainee:
    """Load ``card`` for training: everything frozen but fresh LoRA adapters on the LLM (or the
    card's own adapter, trained further)."""
    from peft import LoraConfig, get_peft_model

    loaded = load_vlm(card, trainable=True)
    model = loaded.model
    for p in model.parameters():
        p.requires_grad_(False)
    if card.adapter is None:
        lora = LoraConfig(
            r=settings.rank,
            lora_alpha=settings.alpha,
            lora_dropout=settings.dropout,
            target_modules=settings.target_modules,
            bias="none",
        )
        model = get_peft_model(model, lora)
    else:  # continue training the card's adapter
        for name, p in model.named_parameters():
            if "lora_" in name:
                p.requires_grad_(True)
    model.train()
    trainable = [p for p in model.parameters() if p.requires_grad]
    n_train = sum(p.numel() for p in trainable)
    n_total = sum(p.numel() for p in model.parameters())
    return _Trainee(model, loaded, trainable, n_train, n_total)


def _on_device(trainee: _Trainee, encoded: Any) -> Any:
    """An encoded sample on the model's device (images in its dtype)."""
    batch = encoded.to(trainee.loaded.device)
    if "pixel_values" in batch:
        batch["pixel_values"] = batch["pixel_values"].to(trainee.loaded.dtype)
    return batch


def _mean_loss(trainee: _Trainee, encoded: list[Any]) -> float:
    """Mean loss over every sample, without dropout."""
    import torch

    model = trainee.model
    model.eval()
    with torch.no_grad():
        values = [float(model(**_on_device(trainee, enc)).loss) for enc in encoded]
    model.train()
    return sum(values) / len(values)


def _train_steps(
    trainee: _Trainee,
    encoded: list[Any],
    settings: LoraSettings,
    log: Callable[[str], None] | None,
) -> list[float]:
    """``settings.steps`` AdamW steps of ``grad_accum`` samples each (shuffled epochs); the loss
    of every step."""
    import torch

    model, trainable = trainee.model, trainee.trainable
    optim = torch.optim.AdamW(trainable, lr=settings.lr, weight_decay=settings.weight_decay)
    order: list[int] = []
    losses: list[float] = []
    for step in range(settings.steps):
        optim.zero_grad(set_to_none=True)
        total = 0.0
        for _ in range(settings.grad_accum):
            if not order:
                order = list(range(len(encoded)))
                random.shuffle(order)
            loss = model(**_on_device(trainee, encoded[order.pop()])).loss / settings.grad_accum
            loss.backward()
            total += float(loss.detach())
        torch.nn.utils.clip_grad_norm_(trainable, settings.max_grad_norm)
        optim.step()
        if not math.isfinite(total):
            raise ConfigError(f"loss became {total} at step {step}; lower --lr")
        losses.append(total)
        if log:
            log(f"step {step + 1}/{settings.steps}: loss {total:.4f}")
    return losses


@dataclass(frozen=True, kw_only=True)
class FinetuneArgs:
    """LoRA fine-tuning on exported samples."""

    model: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="MODEL")]
    """Checkpoint directory, card .toml or card name."""
    data: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="DATA")]
    """Folder written by python -m traj_vln_mj.dataset."""
    out: str
    """Adapter directory to write."""
    steps: int = 100
    lr: float = 1e-4
    rank: int = 32
    alpha: int = 64
    grad_accum: int = 1
    max_samples: int | None = None
    device: str | None = None
    """auto | cpu | cuda | cuda:N."""
    dtype: str | None = None
    """auto | bfloat16 | float32."""


def main(argv: list[str] | None = None) -> int:
    """CLI (see the module doc)."""
    return cli.run(
        FinetuneArgs,
        execute,
        argv,
        prog="python -m traj_vln_mj.finetune",
        signals=cli.Signals.RAISE,
    )


def execute(args: FinetuneArgs) -> int:
    """Train the adapter the arguments describe; print its losses and path."""
    options = {k: v for k, v in (("device", args.device), ("dtype", args.dtype)) if v}
    result = train_lora(
        args.model,
        args.data,
        out_dir=args.out,
        max_samples=args.max_samples,
        settings=LoraSettings(
            steps=args.steps,
            lr=args.lr,
            rank=args.rank,
            alpha=args.alpha,
            grad_accum=args.grad_accum,
        ),
        log=print,
        **options,
    )
    print(f"initial_loss: {result.initial_loss:.4f}")
    print(f"final_loss: {result.final_loss:.4f}")
    print(f"seconds: {result.seconds:.1f}")
    print(f"adapter: {result.adapter_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
