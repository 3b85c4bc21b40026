"""Export teacher samples for fine-tuning.

``python -m traj_vln_mj.dataset SCENE_OR_EPISODES --out DIR [--card CARD --every-actions 4]``

The teacher planner (the paper's supervision) drives episodes through the normal episode loop; the
planner calls are sampled as the paper samples its trajectories (every 4 actions, see below) and
written as the paper forms its samples: instruction, history images, current image, (down-looking
image,) and the target text (a trajectory ``[u,v] ...``, a run of turns, or ``STOP``).

Layout (the JSONL + images layout of Qwen-VL fine-tuning code: ``messages`` in the Hugging Face
multimodal chat format, image paths relative to the folder, and the same paths in order in
``images``)::

    DIR/samples.jsonl        one sample per line
    DIR/images/<id>_h<k>.png history frames, <id>_cur.png current view, <id>_down.png down view
    DIR/dataset_info.json    format, counts, image sizes, the prompts' card

A line::

    {"id": "plain_room-ep0-c003", "kind": "trajectory" | "turn" | "stop",
     "images": ["images/..._h0.png", ..., "images/..._cur.png", "images/..._down.png"],
     "messages": [
       {"role": "user", "content": [{"type": "text", "text": "...instruction..."},
                                    {"type": "image", "image": "images/..._h0.png"}, ...]},
       {"role": "assistant", "content": [{"type": "text", "text": "↓"}]},
       {"role": "user", "content": [{"type": "image", "image": "images/..._down.png"}, ...]},
       {"role": "assistant", "content": [{"type": "text", "text": "[0.503,0.911] ..."}]}],
     "target": "[0.503,0.911] ...", "instruction": "...", "scene": "...", "episode_id": "...",
     "call_index": 3, "actions": 2}

A ``trajectory`` sample holds both turns (the model is trained on ``↓`` and on the trajectory);
``turn`` and ``stop`` samples end after the first assistant turn. The user turns are built by
:mod:`traj_vln_mj.planners.chat` from a policy card's prompts (``--card``; default: the paper's
defaults), exactly as :class:`~traj_vln_mj.planners.vlm.VlmPlanner` builds them at inference.

Sampling ("every 4 actions"): the paper samples VLN-CE trajectories every 4 actions (an action =
a 0.25 m move or a 15 degree turn). One planner call of our loop executes a number of such actions:
a run of k arrows = k actions, a trajectory step = ceil(distance moved / 0.25 m) actions (at least
1), STOP = 1. A call is exported when at least ``every_actions`` actions have been executed since
the previous exported call (the first call of an episode and the STOP call are always exported);
``--every-actions 0`` exports every call.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Annotated, Any

import numpy as np
import tyro

from traj_vln_mj import cli
from traj_vln_mj.atomic import atomic_write_json
from traj_vln_mj.config_tree import (
    ControllerBlock,
    EpisodeBlocks,
    PlantBlock,
    TimingBlock,
    episode_config,
)
from traj_vln_mj.control.base import PlantKind
from traj_vln_mj.control.guard import Guard
from traj_vln_mj.episode import PlanningMode, run_episode
from traj_vln_mj.errors import ConfigError, TrajVlnError
from traj_vln_mj.image_io import atomic_write_png
from traj_vln_mj.interrupts import (
    SignalInterrupt,
    checkpoint,
    exit_with,
    received,
    received_name,
    signal_flags,
    signal_name,
)
from traj_vln_mj.outcomes import Termination, signal_exit_code
from traj_vln_mj.planners import make_planner
from traj_vln_mj.planners.base import ImageConfig
from traj_vln_mj.planners.card import PolicyCard, card_from_dict, load_card
from traj_vln_mj.planners.chat import stage1_messages, stage2_messages
from traj_vln_mj.scene import load_scene
from traj_vln_mj.world import build_world

#: VLN-CE's forward step (metres); one action.
FORWARD_STEP = 0.25


def call_actions(record: Any) -> int:
    """How many VLN-CE actions a planner call executed (see the module doc)."""
    parsed = record.stage1_parsed or ""
    if parsed.startswith("Turn("):
        return abs(int(parsed[5:-1]))
    if parsed == "Stop" or record.pose_before is None or record.pose_after is None:
        return 1
    moved = math.hypot(
        record.pose_after[0] - record.pose_before[0], record.pose_after[1] - record.pose_before[1]
    )
    return max(1, math.ceil(moved / FORWARD_STEP - 1e-6))


def sample_kind(record: Any) -> str | None:
    """``trajectory`` | ``turn`` | ``stop`` for a call with a usable teacher answer, else None."""
    parsed = record.stage1_parsed or ""
    if record.error:
        return None
    if parsed == "Stop":
        return "stop"
    if parsed.startswith("Turn("):
        return "turn"
    if parsed == "LookDown" and record.stage2_text and record.stage2_request is not None:
        return "trajectory"
    return None


def _save_png(path: Path, rgb: np.ndarray) -> None:
    atomic_write_png(path, rgb, compression=3)


def sample_from_call(
    record: Any,
    *,
    card: PolicyCard,
    sample_id: str,
    out_dir: Path,
    scene: str,
    episode_id: str,
    actions: int,
) -> dict[str, Any] | None:
    """Write the images of one call and return its JSONL sample (None if not a sample)."""
    kind = sample_kind(record)
    if kind is None:
        return None
    req1 = record.stage1_request
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    paths: dict[tuple[str, int], str] = {}
    for k, h in enumerate(req1.history):
        paths[("history", k)] = f"images/{sample_id}_h{k}.png"
        _save_png(out_dir / paths[("history", k)], h)
    paths[("current", 0)] = f"images/{sample_id}_cur.png"
    _save_png(out_dir / paths[("current", 0)], req1.current)
    if kind == "trajectory":
        paths[("down", 0)] = f"images/{sample_id}_down.png"
        _save_png(out_dir / paths[("down", 0)], record.stage2_request.down)
    order: list[str] = []

    def item(kind_: str, index: int) -> dict[str, Any]:
        order.append(paths[(kind_, index)])
        return {"type": "image", "image": paths[(kind_, index)]}

    n = len(req1.history)
    stage1_answer = (record.stage1_text or "").strip()
    if kind == "trajectory":
        messages = stage2_messages(card, req1.instruction, n, stage1_answer, item)
        target = record.stage2_text.strip()
    else:
        messages = stage1_messages(card, req1.instruction, n, item)
        target = stage1_answer
    messages.append({"role": "assistant", "content": [{"type": "text", "text": target}]})
    return {
        "id": sample_id,
        "kind": kind,
        "images": order,
        "messages": messages,
        "target": target,
        "instruction": req1.instruction,
        "scene": scene,
        "episode_id": episode_id,
        "call_index": int(record.index),
        "actions": int(actions),
    }


@dataclass
class _Sampler:
    """Collects the sampled calls of one episode (``on_call`` of the loop)."""

    card: PolicyCard
    out_dir: Path
    scene: str
    episode_id: str
    every_actions: int
    samples: list[dict[str, Any]] = field(default_factory=list)
    _since: int = 0
    _first: bool = True

    def __call__(self, record: Any) -> None:
        kind = sample_kind(record)
        actions = call_actions(record)
        due = (
            self._first
            or kind == "stop"
            or self.every_actions <= 0
            or self._since >= self.every_actions
        )
        self._first = False
        if due and kind is not None:
            sid = f"{_safe(self.scene)}-{_safe(self.episode_id)}-c{record.index:03d}"
            sample = sample_from_call(
                record,
                card=self.card,
                sample_id=sid,
                out_dir=self.out_dir,
                scene=self.scene,
                episode_id=self.episode_id,
                actions=actions,
            )
            if sample is not None:
                self.samples.append(sample)
                self._since = 0
        self._since += actions


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(text))


def export_samples(
    scene: Any,
    out_dir: str | Path,
    *,
    episodes: Iterable[Any] | None = None,
    card: PolicyCard | None = None,
    every_actions: int = 4,
    patch_multiple: int = 32,
    config: Any = None,
    max_episodes: int | None = None,
    append: bool = False,
    plant: PlantKind = PlantKind.KINEMATIC,
    guard: Guard = Guard.ON,
    planner_latency: str = "0",
    planning: str = "sync",
) -> dict[str, Any]:
    """Run the teacher on ``episodes`` of ``scene`` (default: all its episodes) and export samples.

    ``plant``: ``kinematic`` or ``physics`` (the G1 walking on its locomotion policy: the images
    are rendered from the swaying torso); ``guard``: ``on`` or ``off`` (nothing keeps the robot
    off obstacles before contact: :mod:`traj_vln_mj.control.guard`). ``planner_latency`` /
    ``planning``: the loop's timing (:class:`~traj_vln_mj.episode.EpisodeConfig`; used when
    ``config`` is None). Returns the dataset info (also written to ``dataset_info.json``).
    """

    timing = TimingBlock(planner_latency=planner_latency, planning=PlanningMode(planning))
    config = config or episode_config(EpisodeBlocks(timing=timing))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    card = card or card_from_dict({"checkpoint": "unused"})
    images = image_config(card, patch_multiple)
    eps = episodes_to_export(scene, episodes, max_episodes)
    teacher = make_planner(
        "teacher", images=images, coord_scale=card.coord_scale, decimals=card.decimals
    )
    export = _Export(card, out, str(getattr(scene, "name", "scene")), every_actions)
    interrupted: SignalInterrupt | None = None
    world = build_world(scene, plant=plant, guard=guard, seed=config.seed)
    try:
        with (out / "samples.jsonl").open("a" if append else "w", encoding="utf-8") as fh:
            export.run(world, teacher, config, eps, fh)
    except SignalInterrupt as exc:
        interrupted = exc
    finally:
        teacher.close()
        world.close()
    info = dataset_info(export, images, episodes=len(eps), plant=plant, guard=guard)
    atomic_write_json(out / "dataset_info.json", info)
    if interrupted is not None or received() is not None:
        raise interrupted or SignalInterrupt(received() or 2)
    return info


def image_config(card: PolicyCard, patch_multiple: int) -> ImageConfig:
    """The images the card's model sees (history, current, down), sides a multiple of
    ``patch_multiple`` px."""
    return ImageConfig(
        history_count=card.history_count,
        history_size=card.history_size,
        current_size=card.current_size,
        down_size=card.down_size,
        patch_multiple=patch_multiple,
    )


def episodes_to_export(
    scene: Any, episodes: Iterable[Any] | None, max_episodes: int | None
) -> list[Any]:
    """``episodes`` (default the scene's), at most ``max_episodes``; none is a ConfigError."""
    eps = list(episodes if episodes is not None else scene.episodes)
    if max_episodes is not None:
        eps = eps[:max_episodes]
    if not eps:
        raise ConfigError(
            f"scene {getattr(scene, 'name', scene)!r} has no episodes to export; "
            "give an episodes file"
        )
    return eps


@dataclass
class _Export:
    """The episodes' samples as they are written: counts per kind and each termination."""

    card: PolicyCard
    out_dir: Path
    scene_name: str
    every_actions: int
    counts: dict[str, int] = field(default_factory=lambda: {"trajectory": 0, "turn": 0, "stop": 0})
    terminations: list[str] = field(default_factory=list)

    def run(self, world: Any, teacher: Any, config: Any, eps: list[Any], fh: IO[str]) -> None:
        """Each episode on ``world`` (reseeded by the loop), its samples appended to ``fh``; a
        signal ends the export between episodes, an interrupted episode's samples left out."""
        for ep in eps:
            checkpoint()  # between episodes: a signal ends the export, the record kept
            sampler = _Sampler(
                self.card, self.out_dir, self.scene_name, str(ep.episode_id), self.every_actions
            )
            result = run_episode(world.episode_io(), teacher, config, episode=ep, on_call=sampler)
            self.terminations.append(result.termination)
            if result.termination == Termination.INTERRUPTED:
                break  # its samples are left out: the export holds whole episodes only
            for s in sampler.samples:
                self.counts[s["kind"]] += 1
                fh.write(json.dumps(s, ensure_ascii=False) + "\n")
        checkpoint()


def dataset_info(
    export: _Export, images: ImageConfig, *, episodes: int, plant: PlantKind, guard: Guard
) -> dict[str, Any]:
    """``dataset_info.json``: format, counts, terminations, image sizes, the prompts' card and
    the signal that ended the export early (None; the samples hold the finished episodes)."""
    card = export.card
    return {
        "format": "jsonl+images; messages in the Hugging Face multimodal chat format "
        "(see traj_vln_mj.dataset)",
        "samples": sum(export.counts.values()),
        "kinds": export.counts,
        "episodes": episodes,
        "terminations": export.terminations,
        "every_actions": export.every_actions,
        "plant": PlantKind(plant).value,
        "guard": Guard(guard).value,
        "images": {
            "history_count": images.history_count,
            "history_size": list(images.rounded(images.history_size)),
            "current_size": list(images.rounded(images.current_size)),
            "down_size": list(images.rounded(images.down_size)),
        },
        "coord_scale": card.coord_scale,
        "decimals": card.decimals,
        "card": str(card.source) if card.source else None,
        "signal": received_name(),
    }


def read_samples(folder: str | Path) -> list[dict[str, Any]]:
    """The samples of an exported folder (``samples.jsonl``)."""
    path = Path(folder) / "samples.jsonl"
    if not path.is_file():
        raise ConfigError(
            f"{path} does not exist; export samples with python -m traj_vln_mj.dataset first"
        )
    with path.open(encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def main(argv: list[str] | None = None) -> int:
    """CLI (see the module doc). A signal (SIGINT, SIGTERM) ends the export after the episode in
    progress is cut at its next safe point: ``samples.jsonl`` keeps the finished episodes,
    ``dataset_info.json`` is written with ``signal``, exit code 128 + the signal (130, 143)."""
    with signal_flags():
        try:
            return _main(argv)
        except TrajVlnError as exc:
            got = received()
            if got is None:
                return cli.bad_input(exc)
            signum = got
        except KeyboardInterrupt as exc:
            signum = getattr(exc, "signum", None) or received() or 2
        print(
            f"interrupted ({signal_name(signum)}): the finished episodes' samples are kept",
            file=sys.stderr,
        )
        return signal_exit_code(signum)


@dataclass(frozen=True, kw_only=True)
class DatasetArgs:
    """Export teacher samples for fine-tuning."""

    source: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SOURCE")]
    """A scene name or scene path (its episodes), or an episodes .json/.json.gz with --scene."""
    out: str
    """Output folder."""
    scene: str | None = None
    """The scene of an episodes file."""
    card: str | None = None
    """Policy card whose prompts/image sizes to use (default: paper's)."""
    every_actions: int = 4
    patch_multiple: int = 32
    """Image side multiple: 32 (Qwen3-VL) or 28 (Qwen2.5-VL)."""
    max_episodes: int | None = None
    plant: Annotated[PlantBlock, tyro.conf.OmitArgPrefixes] = PlantBlock()
    timing: Annotated[TimingBlock, tyro.conf.OmitArgPrefixes] = TimingBlock()
    controller: Annotated[ControllerBlock, tyro.conf.OmitArgPrefixes] = ControllerBlock()


def _main(argv: list[str] | None) -> int:
    args = cli.parse(DatasetArgs, argv, prog="python -m traj_vln_mj.dataset")

    src = Path(args.source)
    if src.suffix in (".json", ".gz") and src.is_file():
        if not args.scene:
            raise ConfigError("an episodes file needs --scene SCENE")
        scene = load_scene(args.scene, episodes=src)
    else:
        scene = load_scene(args.source)
    card = load_card(args.card, resolve_paths=False) if args.card else None
    info = export_samples(
        scene,
        args.out,
        card=card,
        every_actions=args.every_actions,
        patch_multiple=args.patch_multiple,
        max_episodes=args.max_episodes,
        plant=args.plant.plant,
        guard=args.plant.guard,
        config=episode_config(EpisodeBlocks(timing=args.timing, controller=args.controller)),
    )
    for key in ("samples", "episodes"):
        print(f"{key}: {info[key]}")
    for kind, n in info["kinds"].items():
        print(f"{kind}: {n}")
    print(f"out: {Path(args.out).resolve()}")
    return 0


if __name__ == "__main__":
    exit_with(main)
