"""Questions over long recordings (issue 27): per-question latency at 1k, 5k and 20k candidate views.

CPU part: for lite, the tiny BLIP-2, and the tiny BLIP-2 with `shortlist=256`, one memory of --views[-1] views
(cube faces of small distinct frames) is made in the real store: 64 frames are really encoded, and every other
frame's file holds the features of one of them, each value scaled by 1 + U(-0.05, 0.05), so that building the
20k-view memory costs no encoding (question latency does not depend on the values beyond what the noise keeps:
distinct embeddings, scores above and below gamma). For each size, a question is `Pipeline.select` (scoring and
DAGS, the whole per-question path) on the memory of the first frames, opened beforehand: the median of
--repeats questions, other ones at each size. It prints the growth factor from the first size to the last (goals: lite <= 5x,
the tiny BLIP-2 with its shortlist <= 3x; without the shortlist ITM runs on every view, so it grows with them).

With --gpu: the real-size BLIP-2 architecture (random weights, fp16 vision) on the GPU: 1020 views really
encoded and tiled (with the same noise) to each of --gpu-views, the states on the device; per-question seconds
of ITM alone and of shortlist=256, and the peak GPU memory of each. `--gpu-arch tiny` runs the same on the tiny
architecture (on the CPU where there is no GPU), to check the script.

    python benchmarks/growing_questions.py                         # 1000, 5000, 20000 views
    python benchmarks/growing_questions.py --gpu                   # also the real-size architecture
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from omnieqa.episode import load_episode
from omnieqa.evaluation.openeqa import load_questions
from omnieqa.images import write_image
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.pipeline import Pipeline
from omnieqa.store import hash_recorded
from omnieqa.store.frames import FrameStore
from omnieqa.testing import make_real_size_blip2, make_tiny_blip2

SEED_FRAMES = 64
SHORTLIST = 256
SIZE = (64, 32)  # frame width x height: faces of 16 px, each model resizes its input anyway


def jittered(features: dict[str, torch.Tensor], rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Each floating value scaled by 1 + U(-0.05, 0.05) (positive stays positive: lite's probabilities)."""
    out = {}
    for key, value in features.items():
        if value.is_floating_point():
            scale = torch.from_numpy(rng.uniform(0.95, 1.05, value.shape)).to(value.dtype)
            value = value * scale
        out[key] = value
    return out


def long_episode(folder: Path, n_frames: int, model, cache: Path, settings: ProjectionSettings):
    """An episode of n_frames distinct frames whose memory is complete in `cache` (see the module docstring)."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for i in range(n_frames):
        write_image(folder / f"{i:06d}.png", rng.integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8))
    episode = load_episode(folder)
    seed = build_memory(replace(episode, frames=episode.frames[:SEED_FRAMES]), model, cache, settings,
                        show_progress=False)
    store = FrameStore(seed.root)
    stored = [store.read(h, seed.key, seed.stored_keys) for h in seed.frame_hashes]
    for i, frame in enumerate(episode.frames[SEED_FRAMES:], SEED_FRAMES):
        store.write(hash_recorded(frame.path)["hash"], jittered(stored[i % SEED_FRAMES], rng), seed.key)
    return episode


def per_question(pipeline: Pipeline, episode, questions: list[str]) -> tuple[float, float]:
    """(seconds to open the memory and answer a first question, median seconds of the next questions)."""
    start = time.perf_counter()
    pipeline.select(episode, "what is in the room?")
    opened = time.perf_counter() - start
    seconds = []
    for question in questions:
        start = time.perf_counter()
        pipeline.select(episode, question)
        seconds.append(time.perf_counter() - start)
    return opened, float(np.median(seconds))


def cpu_section(tmp: Path, sizes: list[int], repeats: int) -> None:
    tmp.mkdir(parents=True, exist_ok=True)
    # distinct questions per size: lite keeps a question's label distribution, which a repeat would not pay for
    asked = list(dict.fromkeys(q.question for q in load_questions("hm3d")))[:repeats * len(sizes)]
    settings = ProjectionSettings(face_size=SIZE[0] // 4)
    blip2 = f"blip2:local:{make_tiny_blip2(tmp / 'blip2')}"
    rows = {"lite": ("lite", ""), "tiny-blip2": (blip2, ""), f"tiny-blip2 shortlist={SHORTLIST}":
            (blip2, f",shortlist={SHORTLIST}")}
    models = {}
    print(f"questions over long memories: cube faces of {SIZE[0]}x{SIZE[1]} frames, median of {repeats} questions")
    for name, (spec, variant) in rows.items():
        model = models.setdefault(spec, load_model(spec, device="cpu"))
        cache = tmp / f"cache-{spec.split(':')[0]}"
        folder = tmp / f"episode-{spec.split(':')[0]}"
        episode = load_episode(folder) if folder.exists() else long_episode(folder, sizes[-1] // 6, model, cache,
                                                                           settings)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the pretrained-BLIP-2 warning
            pipeline = Pipeline(f"ours:model={spec},face_size={settings.face_size}{variant}", model=model,
                                device="cpu", cache_dir=cache, show_progress=False)
        latency = []
        for i, views in enumerate(sizes):
            prefix = replace(episode, frames=episode.frames[:views // 6])
            opened, seconds = per_question(pipeline, prefix, asked[i * repeats:(i + 1) * repeats])
            latency.append(seconds)
            print(f"  {name:24s} {views // 6 * 6:6d} views  open + first {opened:7.2f} s  "
                  f"per question {seconds * 1000:8.1f} ms")
        print(f"  {name:24s} growth {sizes[0]} -> {sizes[-1]} views: {latency[-1] / latency[0]:.2f}x")


def gpu_section(tmp: Path, sizes: list[int], arch: str, repeats: int) -> None:
    tmp.mkdir(parents=True, exist_ok=True)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    folder = make_tiny_blip2(tmp / "gpu_tiny") if arch == "tiny" else make_real_size_blip2(tmp / "real", torch.float16)
    model = load_model(f"blip2:local:{folder}", device=device)
    rng = np.random.default_rng(0)
    pixels = [rng.integers(0, 256, (512, 512, 3), dtype=np.uint8) for _ in range(16)]
    encoded = model.encode([pixels[i % 16] for i in range(1020)])
    questions = [q.question for q in load_questions("hm3d")[:repeats]]
    name = torch.cuda.get_device_name() if device == "cuda" else "CPU"
    print(f"\n{arch} BLIP-2 architecture, random weights, {model.dtype} vision, on {name}")
    for views in sizes:
        rows = torch.arange(views) % 1020
        features = model.prepare(jittered({k: v[rows] for k, v in encoded.items()}, rng))
        for label, shortlist in (("ITM on every view", None), (f"shortlist={SHORTLIST}", SHORTLIST)):
            if device == "cuda":
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
            model.score(features, questions[:1], shortlist=shortlist)
            seconds = []
            for question in questions:
                start = time.perf_counter()
                model.score(features, [question], shortlist=shortlist)
                if device == "cuda":
                    torch.cuda.synchronize()
                seconds.append(time.perf_counter() - start)
            peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else float("nan")
            print(f"  {views:6d} views  {label:18s} per question {np.median(seconds):8.3f} s  "
                  f"peak GPU memory {peak:6.1f} GiB")
        del features


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", default="1000,5000,20000", help="memory sizes, in candidate views")
    parser.add_argument("--repeats", type=int, default=7, help="questions timed per size")
    parser.add_argument("--gpu", action="store_true", help="also the real-size architecture on the GPU")
    parser.add_argument("--gpu-views", default="1020,20000")
    parser.add_argument("--gpu-arch", choices=["real", "tiny"], default="real")
    parser.add_argument("--skip-cpu", action="store_true")
    args = parser.parse_args()
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_cpu:
            cpu_section(Path(tmp), [int(v) for v in args.views.split(",")], args.repeats)
        if args.gpu:
            gpu_section(Path(tmp), [int(v) for v in args.gpu_views.split(",")], args.gpu_arch, args.repeats)


if __name__ == "__main__":
    main()
