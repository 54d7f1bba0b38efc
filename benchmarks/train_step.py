"""Training speed: optimizer steps per second at batch 16 and the Q-Former chunk size.

    python benchmarks/train_step.py                  # tiny BLIP-2 on the CPU, several chunk sizes
    python benchmarks/train_step.py --real           # real-size blip2-itm-vit-g-coco, random weights (GPU)

With --real: peak GPU memory and the implied time of one epoch over the paper's 441K filtered VQAv2 pairs.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

PAPER_PAIRS = 441_000


def step_seconds(base: Path, examples, out: Path, device: str, chunk: int = 64, steps: int = 6) -> tuple[float, float]:
    """(seconds per optimizer step at batch 16 after a warm-up step, peak GPU GiB of those steps or NaN on a CPU)
    of LoRA fine-tuning `base` on `examples`, checkpoints written under `out`."""
    from omnieqa.training.trainer import TrainConfig, Trainer

    cfg = TrainConfig(base=str(base), batch_size=16, epochs=1, val_fraction=0.0, qformer_chunk=chunk,
                      checkpoint_every=10_000, max_steps=steps + 1)
    trainer = Trainer(cfg, examples, out, device=device, show_progress=False)
    trainer.fit(stop_after=1)  # warm-up step
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    trainer.fit(stop_after=steps)
    if device == "cuda":
        torch.cuda.synchronize()
    per_step = (time.perf_counter() - start) / steps
    return per_step, torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", action="store_true")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--chunks", default="64,128,256")
    args = parser.parse_args()
    from transformers.utils import logging as hf_logging

    from omnieqa.testing import make_real_size_blip2, make_tiny_blip2, make_vqav2
    from omnieqa.training.trainer import Example
    from omnieqa.training.vqav2 import load_pairs

    hf_logging.disable_progress_bar()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = make_vqav2(tmp / "vqa", n_images=16 * (args.steps + 2))
        examples = [Example(p.image, p.question) for p in load_pairs(data)]
        base = make_real_size_blip2(tmp / "real") if args.real else make_tiny_blip2(tmp / "tiny")
        print(f"{'real-size' if args.real else 'tiny'} BLIP-2, batch 16, {device}")
        print(f"{'Q-Former chunk':>15s} {'steps/s':>9s} {'s/step':>8s} {'peak GPU GiB':>13s}")
        for chunk in [int(c) for c in args.chunks.split(",")]:
            per_step, peak = step_seconds(base, examples, tmp / f"out{chunk}", device, chunk, args.steps)
            print(f"{chunk:15d} {1 / per_step:9.2f} {per_step:8.3f} {peak:13.1f}")
            if args.real:
                print(f"{'':15s} one epoch over {PAPER_PAIRS} pairs: {PAPER_PAIRS / 16 * per_step / 3600:.1f} h")


if __name__ == "__main__":
    main()
