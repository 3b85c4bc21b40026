"""Policy cards: one TOML file says how to run one VLM checkpoint as a Traj-VLN planner.

A card names the checkpoint (and an optional PEFT LoRA adapter), the backbone, the prompts of the
two conversation turns, the image sizes, and the output format. Example (every key but
``checkpoint`` is optional; defaults are the paper's setup)::

    name = "qwen3vl-8b-trajvln"
    checkpoint = "${TRAJVLN_QWEN3VL_8B}"      # env vars and ~ expand; relative = card's folder
    adapter = ""                               # PEFT LoRA adapter directory, "" = none
    backbone = "qwen3vl"                       # qwen3vl | qwen25vl (checked against config.json)
    dtype = "auto"                             # auto (CUDA bf16, CPU fp32) | bfloat16 | float32
    device = "auto"                            # auto | cpu | cuda | cuda:N

    [prompts]
    system = ""                                # "" = the chat template's default
    stage1 = "... {instruction} ... {history} ... {current} ..."
    stage2 = "{down} ..."

    [images]
    history_count = 8
    history_size = [392, 392]                  # (width, height) the loop sends, rounded to the
    current_size = [640, 480]                  # patch multiple; the processor may still resize
    down_size = [640, 480]                     # (its min/max pixels): the run records both

    [output]
    coord_scale = 1.0                          # the number standing for 1.0 (1.0 or e.g. 1000)
    decimals = 3                               # decimals of each coordinate (0 for an int grid)
    max_points = 16
    max_turn_steps = 12
    max_new_tokens_stage1 = "auto"             # "auto" (default): the longest answer's tokens + 1
    max_new_tokens_stage2 = "auto"             # an explicit number below that is refused at load
    constrained = true                         # grammar-constrained greedy decoding

Prompt placeholders: ``{instruction}`` and ``{history_count}`` are text; ``{history}`` (all history
images), ``{current}`` (the current image) and, in stage 2, ``{down}`` (the down-looking image)
mark where the images go. ``{{`` and ``}}`` write literal braces. Every error names the card file,
the key, and what is valid.

Token budgets: ``max_new_tokens_stage*`` ``"auto"`` (None in Python) is resolved when the planner
loads, from the checkpoint's tokenizer: the tokens of the longest answer the grammar allows (stage
2: ``max_points`` points at the widest coordinate format, single-space separated; stage 1: STOP,
``↓`` or ``max_turn_steps`` arrows) plus one end token. See
:func:`traj_vln_mj.planners.constrained.answer_token_budget`.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from traj_vln_mj.errors import ConfigError, UnknownNameError
from traj_vln_mj.resources import shipped_dir
from traj_vln_mj.toml_config import check_keys, read_toml

#: Folder of the shipped cards (``--planner NAME`` looks here).
POLICIES_DIR = shipped_dir("policies")

BACKBONES: dict[str, str] = {
    "qwen3vl": "Qwen3-VL (Qwen3VLForConditionalGeneration)",
    "qwen25vl": "Qwen2.5-VL (Qwen2_5_VLForConditionalGeneration)",
}
DTYPES = ("auto", "bfloat16", "float16", "float32")

DEFAULT_SYSTEM_PROMPT = ""
DEFAULT_STAGE1_PROMPT = (
    "You are a humanoid robot following a navigation instruction.\n"
    "Instruction: {instruction}\n"
    "These are {history_count} frames of your past observations: {history}\n"
    "This is your current forward view: {current}\n"
    "Answer STOP if you have arrived, ↓ to look down and draw a trajectory, or a run of ← or → "
    "to turn left or right by 15 degrees per arrow."
)
DEFAULT_STAGE2_PROMPT = (
    "This is the down-looking view: {down}\n"
    "Draw the trajectory to follow as normalized pixel coordinates [u1,v1] [u2,v2] ... from the "
    "bottom centre of the image, near to far."
)

#: The card value of a token budget derived from the tokenizer when the planner loads.
AUTO_BUDGET = "auto"
_BUDGET_KEYS = ("max_new_tokens_stage1", "max_new_tokens_stage2")

#: Placeholders allowed in each prompt: text ones and image markers.
TEXT_PLACEHOLDERS = ("instruction", "history_count")
STAGE1_IMAGE_PLACEHOLDERS = ("history", "current")
STAGE2_IMAGE_PLACEHOLDERS = ("down",)

_TOP_KEYS = ("name", "description", "checkpoint", "adapter", "backbone", "dtype", "device")
_SECTIONS: dict[str, tuple[str, ...]] = {
    "prompts": ("system", "stage1", "stage2"),
    "images": ("history_count", "history_size", "current_size", "down_size"),
    "output": (
        "coord_scale",
        "decimals",
        "max_points",
        "max_turn_steps",
        "max_new_tokens_stage1",
        "max_new_tokens_stage2",
        "constrained",
    ),
}


@dataclass(frozen=True, kw_only=True)
class PolicyCard:
    """A parsed policy card (paths resolved). See the module doc for the TOML layout."""

    name: str
    checkpoint: Path
    source: Path | None = None
    description: str = ""
    adapter: Path | None = None
    backbone: str | None = None
    dtype: str = "auto"
    device: str = "auto"
    system_prompt: str = DEFAULT_SYSTEM_PROMPT
    stage1_prompt: str = DEFAULT_STAGE1_PROMPT
    stage2_prompt: str = DEFAULT_STAGE2_PROMPT
    history_count: int = 8
    history_size: tuple[int, int] = (392, 392)
    current_size: tuple[int, int] = (640, 480)
    down_size: tuple[int, int] = (640, 480)
    coord_scale: float = 1.0
    decimals: int = 3
    max_points: int = 16
    max_turn_steps: int = 12
    #: None = "auto": derived from the tokenizer at load (the longest answer + the end token)
    max_new_tokens_stage1: int | None = None
    max_new_tokens_stage2: int | None = None
    constrained: bool = True

    def with_overrides(self, **overrides: Any) -> PolicyCard:
        """A copy with fields replaced (names checked; paths expanded); validated again."""
        valid = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - valid)
        if unknown:
            raise ConfigError(
                f"unknown policy card field(s) {', '.join(unknown)}; "
                f"valid: {', '.join(sorted(valid))}"
            )
        for key in ("checkpoint", "adapter"):  # paths given as options resolve against the cwd
            if key in overrides:
                value = overrides[key]
                overrides[key] = (
                    None
                    if value in (None, "")
                    else _resolve_path(str(value), Path.cwd(), key, None)
                )
        if overrides.get("checkpoint", self.checkpoint) is None:
            raise ConfigError("the checkpoint option cannot be empty")
        for key in ("history_size", "current_size", "down_size"):
            if key in overrides:
                overrides[key] = tuple(overrides[key])
        for key in _BUDGET_KEYS:
            if overrides.get(key) == AUTO_BUDGET:
                overrides[key] = None
        card = replace(self, **overrides)
        card.validate()
        return card

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the field if any value is invalid."""
        where = f" in {self.source}" if self.source else ""
        if self.backbone is not None and self.backbone not in BACKBONES:
            raise ConfigError(
                f"backbone {self.backbone!r}{where} is not supported; valid: "
                + ", ".join(f"{k} ({v})" for k, v in BACKBONES.items())
            )
        if self.dtype not in DTYPES:
            raise ConfigError(f"dtype {self.dtype!r}{where} is invalid; valid: {', '.join(DTYPES)}")
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", self.device):
            raise ConfigError(
                f"device {self.device!r}{where} is invalid; valid: auto, cpu, cuda, cuda:N, mps"
            )
        if not 0 <= self.history_count <= 64:
            raise ConfigError(
                f"images.history_count{where} must be in [0, 64], got {self.history_count}"
            )
        for key in ("history_size", "current_size", "down_size"):
            size = getattr(self, key)
            if len(size) != 2 or not all(isinstance(s, int) and 8 <= s <= 8192 for s in size):
                raise ConfigError(
                    f"images.{key}{where} must be [width, height] integers in [8, 8192], got {size}"
                )
            if max(size) > 200 * min(size):  # the Qwen-VL processors refuse such images
                raise ConfigError(
                    f"images.{key}{where} must have an aspect ratio of at most 200, got {size}"
                )
        if not self.coord_scale > 0:
            raise ConfigError(f"output.coord_scale{where} must be > 0, got {self.coord_scale}")
        if not 0 <= self.decimals <= 6:
            raise ConfigError(f"output.decimals{where} must be in [0, 6], got {self.decimals}")
        if self.decimals == 0 and self.coord_scale != int(self.coord_scale):
            raise ConfigError(
                f"output.decimals = 0{where} needs an integer coord_scale, got {self.coord_scale}"
            )
        for key, lo, hi in (
            ("max_points", 1, 256),
            ("max_turn_steps", 1, 36),
            ("max_new_tokens_stage1", 1, 256),
            ("max_new_tokens_stage2", 4, 4096),
        ):
            value = getattr(self, key)
            if value is None and key in _BUDGET_KEYS:
                continue
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(
                    f"output.{key}{where} must be an integer"
                    + (f' or "{AUTO_BUDGET}"' if key in _BUDGET_KEYS else "")
                    + f", got {value!r}"
                )
            if not lo <= value <= hi:
                raise ConfigError(f"output.{key}{where} must be in [{lo}, {hi}], got {value}")
        check_prompt(self.stage1_prompt, STAGE1_IMAGE_PLACEHOLDERS, "prompts.stage1", where)
        check_prompt(self.stage2_prompt, STAGE2_IMAGE_PLACEHOLDERS, "prompts.stage2", where)
        check_prompt(self.system_prompt, (), "prompts.system", where)


_PLACEHOLDER = re.compile(r"\{\{|\}\}|\{([^{}]*)\}")


def split_prompt(template: str, values: dict[str, str]) -> list[str | tuple[str]]:
    """Split a prompt into text pieces and image markers.

    Returns a list whose items are text (``str``, with the text placeholders filled from
    ``values``) or 1-tuples ``(name,)`` for image placeholders. Adjacent texts are merged and empty
    ones dropped.
    """
    out: list[str | tuple[str]] = []
    text = ""
    pos = 0
    for m in _PLACEHOLDER.finditer(template):
        text += template[pos : m.start()]
        pos = m.end()
        token = m.group(0)
        if token in ("{{", "}}"):
            text += token[0]
        elif m.group(1) in values:
            text += values[m.group(1)]
        else:
            if text:
                out.append(text)
            text = ""
            out.append((m.group(1),))
    text += template[pos:]
    if text:
        out.append(text)
    return out


def check_prompt(template: str, images: tuple[str, ...], key: str, where: str = "") -> None:
    """Each image placeholder of ``images`` exactly once, no unknown placeholders."""
    counts: dict[str, int] = {}
    for m in _PLACEHOLDER.finditer(template):
        if m.group(1) is None:
            continue
        name = m.group(1)
        if name not in TEXT_PLACEHOLDERS and name not in images:
            valid = ", ".join("{" + n + "}" for n in (*TEXT_PLACEHOLDERS, *images))
            raise ConfigError(f"{key}{where} has unknown placeholder {{{name}}}; valid: {valid}")
        counts[name] = counts.get(name, 0) + 1
    for name in images:
        if counts.get(name, 0) != 1:
            raise ConfigError(
                f"{key}{where} must contain {{{name}}} exactly once (found {counts.get(name, 0)})"
            )


def card_names() -> list[str]:
    """Names of the shipped cards in ``policies/``."""
    return sorted(p.stem for p in POLICIES_DIR.glob("*.toml"))


def find_card(spec: str) -> Path:
    """The card file a spec names: a ``.toml`` path or a card name in ``policies/``."""
    path = Path(spec).expanduser()
    if path.suffix == ".toml":
        if not path.is_file():
            raise ConfigError(f"policy card {path} does not exist")
        return path
    candidate = POLICIES_DIR / f"{spec}.toml"
    if candidate.is_file():
        return candidate
    raise UnknownNameError("policy card", spec, card_names())


def load_card(spec: str | Path, *, resolve_paths: bool = True) -> PolicyCard:
    """Parse a policy card (a ``.toml`` path or a name in ``policies/``); see the module doc.

    ``resolve_paths=False`` keeps checkpoint/adapter as written (no env expansion, no error for
    unset variables): for tools that need only the prompts and image sizes (dataset export).
    """
    path = find_card(str(spec))
    data = read_toml(path, what="policy card")
    return card_from_dict(data, source=path, resolve_paths=resolve_paths)


def card_from_dict(
    data: dict[str, Any], *, source: Path | None = None, resolve_paths: bool = True
) -> PolicyCard:
    """Build a :class:`PolicyCard` from parsed TOML (keys checked, paths resolved)."""
    where = f" in {source}" if source else ""
    check_keys(data, (*_TOP_KEYS, *_SECTIONS), str(source or "policy card"))
    kw: dict[str, Any] = {}
    for key in _TOP_KEYS:
        if key in data:
            kw[key] = _typed(data[key], str, key, where)
    for section, keys in _SECTIONS.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"[{section}]{where} must be a table with keys {', '.join(keys)}")
        check_keys(table, keys, f"{source or 'policy card'}: {section}")
        for key, value in table.items():
            full = f"{section}.{key}"
            if section == "prompts":
                kw[f"{key}_prompt"] = _typed(value, str, full, where)
            elif key.endswith("_size"):
                if (
                    not isinstance(value, list)
                    or len(value) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
                ):
                    raise ConfigError(
                        f"{full}{where} must be [width, height] integers, got {value!r}"
                    )
                kw[key] = (value[0], value[1])
            elif key == "coord_scale":
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise ConfigError(f"{full}{where} must be a number, got {value!r}")
                kw[key] = float(value)
            elif key == "constrained":
                kw[key] = _typed(value, bool, full, where)
            elif key in _BUDGET_KEYS and value == AUTO_BUDGET:
                kw[key] = None
            else:
                if isinstance(value, bool) or not isinstance(value, int):
                    auto = f' or "{AUTO_BUDGET}"' if key in _BUDGET_KEYS else ""
                    raise ConfigError(f"{full}{where} must be an integer{auto}, got {value!r}")
                kw[key] = value
    if not kw.get("checkpoint"):
        raise ConfigError(f"policy card{where} needs `checkpoint` (the checkpoint directory)")
    base = source.parent if source else Path.cwd()
    if resolve_paths:
        kw["checkpoint"] = _resolve_path(kw["checkpoint"], base, "checkpoint", source)
        kw["adapter"] = _resolve_path(kw.get("adapter", ""), base, "adapter", source)
    else:
        kw["checkpoint"] = Path(kw["checkpoint"])
        kw["adapter"] = Path(kw["adapter"]) if kw.get("adapter") else None
    kw.setdefault("name", source.stem if source else kw["checkpoint"].name)
    if kw.get("backbone") == "":
        kw["backbone"] = None
    card = PolicyCard(source=source, **kw)
    card.validate()
    return card


def card_for_checkpoint(checkpoint: str | Path) -> PolicyCard:
    """The default card (the paper's setup) for a bare checkpoint directory."""
    path = Path(checkpoint).expanduser().resolve()
    return PolicyCard(name=path.name, checkpoint=path)


def _typed(value: Any, kind: type, key: str, where: str) -> Any:
    if not isinstance(value, kind):
        raise ConfigError(f"{key}{where} must be a {kind.__name__}, got {value!r}")
    return value


def _resolve_path(value: str, base: Path, key: str, source: Path | None) -> Path | None:
    """Expand env vars and ``~``; relative paths resolve against ``base``. "" -> None."""
    if value == "":
        return None
    expanded = os.path.expanduser(os.path.expandvars(value))
    missing = re.findall(r"\$\{?(\w+)\}?", expanded)
    if missing:
        where = f" in {source}" if source else ""
        raise ConfigError(
            f"{key} {value!r}{where} uses unset environment variable(s) {', '.join(missing)}: "
            f"set them to the {key} path or edit the card"
        )
    path = Path(expanded)
    return (path if path.is_absolute() else base / path).resolve()
