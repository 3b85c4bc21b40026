"""Per-call latency of the VLM planner: stage 1, stage 2, tokens/s.

    python bench/bench_planner.py [--device cpu|cuda|auto] [--repeats 3] [--arch qwen3vl]

1. The tiny random checkpoint (``traj_vln_mj.tiny``) loaded through the real loading path, at the
   paper's image sizes: 8 history frames 392x392 (rounded to the patch multiple), current and
   down-looking views 640x480.
2. With CUDA (``--device cuda``, or ``auto`` when a GPU is present): the same for a
   Qwen3-VL-8B-sized model (Qwen3-VL-8B-Instruct's config, random bf16 weights built from the
   config: no download), with the tiny checkpoint's tokenizer and processor. Skipped with a
   message on CPU.

Prints ``name: value`` lines. Random weights answer arbitrary (but grammar-constrained) text, so
the token counts vary; tokens/s is new tokens over the time of ``generate``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from traj_vln_mj.planners.base import Stage1Request, Stage2Request  # noqa: E402


def _requests(images, seed: int = 0):
    rng = np.random.default_rng(seed)

    def img(size):
        w, h = images.rounded(size)
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)

    r1 = Stage1Request(
        instruction="Walk past the sofa, turn left at the kitchen and stop at the door.",
        history=tuple(img(images.history_size) for _ in range(images.history_count)),
        current=img(images.current_size),
    )
    return r1, Stage2Request(stage1=r1, stage1_answer="↓", down=img(images.down_size))


def bench(planner, prefix: str, repeats: int) -> None:
    """Run stage 1 and stage 2 ``repeats`` times (after a warm-up) and print the figures."""
    r1, r2 = _requests(planner.images)
    planner.stage1(r1)
    planner.stage2(r2)  # warm-up
    rows = {1: [], 2: []}
    for _ in range(repeats):
        for stage, call, req in ((1, planner.stage1, r1), (2, planner.stage2, r2)):
            t0 = time.perf_counter()
            call(req)
            wall = time.perf_counter() - t0
            rows[stage].append((wall, dict(planner.last_call)))
    for stage in (1, 2):
        walls = [w for w, _ in rows[stage]]
        new = [c["new_tokens"] for _, c in rows[stage]]
        gen = [c["seconds"] for _, c in rows[stage]]
        print(f"{prefix}.stage{stage}.latency_s: {statistics.median(walls):.4f}")
        print(f"{prefix}.stage{stage}.prompt_tokens: {rows[stage][0][1]['prompt_tokens']}")
        print(f"{prefix}.stage{stage}.new_tokens: {statistics.median(new):.0f}")
        print(f"{prefix}.stage{stage}.tokens_per_s: {sum(new) / max(sum(gen), 1e-9):.1f}")
    per_call = statistics.median([w for w, _ in rows[1]]) + statistics.median(
        [w for w, _ in rows[2]]
    )
    print(f"{prefix}.call_latency_s: {per_call:.4f}")


def qwen3vl_8b_config(tokenizer):
    """Qwen3-VL-8B-Instruct's architecture, with the given tokenizer's special token ids."""
    from transformers import Qwen3VLConfig

    text = dict(
        vocab_size=151936,
        hidden_size=4096,
        intermediate_size=12288,
        num_hidden_layers=36,
        num_attention_heads=32,
        num_key_value_heads=8,
        head_dim=128,
        max_position_embeddings=262144,
        rms_norm_eps=1e-6,
        rope_parameters={
            "rope_type": "default",
            "rope_theta": 5_000_000.0,
            "mrope_section": [24, 20, 20],
            "mrope_interleaved": True,
        },
    )
    vision = dict(
        depth=27,
        hidden_size=1152,
        intermediate_size=4304,
        num_heads=16,
        patch_size=16,
        spatial_merge_size=2,
        temporal_patch_size=2,
        out_hidden_size=4096,
        num_position_embeddings=2304,
        deepstack_visual_indexes=[8, 16, 24],
    )
    ids = {
        k: tokenizer.convert_tokens_to_ids(t)
        for k, t in (
            ("image_token_id", "<|image_pad|>"),
            ("video_token_id", "<|video_pad|>"),
            ("vision_start_token_id", "<|vision_start|>"),
            ("vision_end_token_id", "<|vision_end|>"),
        )
    }
    return Qwen3VLConfig(text_config=text, vision_config=vision, **ids)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--arch", default="qwen3vl", choices=["qwen3vl", "qwen25vl"])
    parser.add_argument(
        "--max-new-tokens-stage2",
        type=int,
        default=None,
        help="stage-2 token budget (default: auto, the longest answer of --max-points points)",
    )
    parser.add_argument("--max-points", type=int, default=16, help="the paper's card: 16")
    parser.add_argument("--skip-tiny", action="store_true")
    args = parser.parse_args(argv)

    import torch

    from traj_vln_mj.planners.vlm import VlmPlanner
    from traj_vln_mj.tiny import write_tiny_card, write_tiny_checkpoint

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    print(f"torch: {torch.__version__}")
    print(f"device: {device}")
    print(f"threads: {torch.get_num_threads()}")
    paper = dict(
        history_count=8,
        history_size=(392, 392),
        current_size=(640, 480),
        down_size=(640, 480),
    )
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ckpt = write_tiny_checkpoint(Path(tmp) / "tiny", args.arch)
        card = write_tiny_card(
            Path(tmp) / "tiny.toml",
            ckpt,
            args.arch,
            max_points=args.max_points,
            max_new_tokens_stage2=args.max_new_tokens_stage2,
        )
        print(f"tiny.write_s: {time.perf_counter() - t0:.2f}")
        if not args.skip_tiny:
            t0 = time.perf_counter()
            tiny = VlmPlanner(str(card), device=device, dtype="float32", **paper)
            print(f"tiny.load_s: {time.perf_counter() - t0:.2f}")
            print(f"tiny.patch_multiple: {tiny.images.patch_multiple}")
            bench(tiny, f"tiny_{args.arch}_{device}", args.repeats)
            processor = tiny.processor
            tiny.close()
        if device != "cuda":
            print("qwen3vl_8b: skipped (needs --device cuda and a GPU)")
            return 0
        from traj_vln_mj.planners.card import load_card
        from traj_vln_mj.planners.vlm import LoadedVlm, load_processor

        tiny_q3 = write_tiny_checkpoint(Path(tmp) / "tiny_q3", "qwen3vl")
        processor = load_processor(tiny_q3, "qwen3vl")
        from transformers import Qwen3VLForConditionalGeneration

        t0 = time.perf_counter()
        torch.manual_seed(0)
        with torch.device("cuda"):
            model = Qwen3VLForConditionalGeneration._from_config(
                qwen3vl_8b_config(processor.tokenizer), dtype=torch.bfloat16
            ).eval()
        torch.cuda.synchronize()
        n_params = sum(p.numel() for p in model.parameters())
        print(f"qwen3vl_8b.params_b: {n_params / 1e9:.2f}")
        print(f"qwen3vl_8b.build_s: {time.perf_counter() - t0:.1f}")
        card8 = load_card(
            str(write_tiny_card(Path(tmp) / "q3.toml", tiny_q3, "qwen3vl"))
        ).with_overrides(device="cuda", dtype="bfloat16", **paper)
        planner = VlmPlanner.from_loaded(
            card8, LoadedVlm(model, processor, "qwen3vl", "qwen3_vl", "cuda", torch.bfloat16)
        )
        bench(planner, "qwen3vl_8b_cuda_bf16", args.repeats)
        print(f"qwen3vl_8b.max_memory_gib: {torch.cuda.max_memory_allocated() / 2**30:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
