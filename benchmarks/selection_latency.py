"""Per-question latency with the episodic memory against recomputing everything per question (the paper's way).

    python benchmarks/selection_latency.py                 # CPU: tiny BLIP-2, RSS, disk, real-size FLOPs
    python benchmarks/selection_latency.py --gpu           # also the real-size architecture on the GPU

Sections:
1. a 170-frame synthetic episode (1020 cube faces) and the tiny BLIP-2 of the test suite: time per question with
   the memory (Q-Former + ITM over kept vision states) and recomputing everything per question (decode, project,
   preprocess, vision encoder, Q-Former), and their ratio; and the time to re-open the complete memory when the
   manifest's hash records are trusted (`omnieqa.store.hashes`' rule) against hashing every frame again;
2. peak RSS of ingest (a fresh process each) for 170 and 340 frames: streaming keeps it flat;
3. the memory's size on disk, and what the real model keeps per view (677 x 1408 fp16 + a 768-d embedding);
4. FLOPs per view (vision encoder) and per view-question pair (Q-Former + ITM) of the real-size
   blip2-itm-vit-g-coco architecture (counted by torch's FlopCounterMode on the meta device), and the expected
   real-size ratio;
5. with --gpu: the real-size architecture with random weights, fp16 vision encoder, 1020 views: time to build
   the memory and time per question;
6. the selectors over 1020 candidates with 768-d embeddings: DAGS (no fallback, and forced through its
   fallbacks), MMR, Top-K, median microseconds (the paper's Table S4 reports 0.001 s for DAGS).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SHORTLIST = 256  # BLIP-2's two-stage relevance: ITC over every view, ITM on this many
QUESTIONS = ["where is the bed", "what color is the sofa", "is there a tv in the room", "where did i leave the dog",
             "how many chairs are at the table"]


def synthetic_episode(folder: Path, n_frames: int, width: int = 512) -> Path:
    """n_frames equirectangular JPEGs: the sample panoramas turned to random headings (so no two are equal)."""
    import cv2

    from omnieqa.images import read_image, write_image

    sources = [cv2.resize(read_image(p), (width, width // 2), interpolation=cv2.INTER_AREA)
               for p in sorted((REPO / "examples" / "sample_episode").glob("*.jpg"))]
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n_frames):
        frame = np.roll(sources[i % len(sources)], int(rng.integers(width)), axis=1)
        write_image(folder / f"{i:05d}.jpg", frame)
    return folder


def peak_rss_mb(episode: Path, model_dir: Path, cache: Path, face: int) -> float:
    code = f"""
import resource, torch
torch.set_num_threads(2)
from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
build_memory(load_episode({str(episode)!r}), load_model({'blip2:local:' + str(model_dir)!r}, device='cpu'),
             {str(cache)!r}, ProjectionSettings(face_size={face}), show_progress=False)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def real_size_flops(text_tokens: int = 12) -> tuple[float, float]:
    """(GFLOP per view for the vision encoder, GFLOP per view-question pair for Q-Former + ITM)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode
    from transformers import Blip2ForImageTextRetrieval

    from omnieqa.models.blip2 import itm_logits
    from omnieqa.testing import blip2_itm_vit_g_config

    config = blip2_itm_vit_g_config()
    with torch.device("meta"), torch.no_grad(), FlopCounterMode(display=False) as vision_counter:
        vision = Blip2ForImageTextRetrieval(config).vision_model(pixel_values=torch.empty(1, 3, 364, 364))
    tokens = vision.last_hidden_state.shape[1]
    # The Q-Former's mask code reads values, which meta tensors lack: count it on a real (CPU) model whose
    # vision tower is cut to one layer, which the pair computation never runs.
    config.vision_config.num_hidden_layers = 1
    model = Blip2ForImageTextRetrieval(config).eval()
    ids = torch.zeros(1, text_tokens, dtype=torch.long)
    states = torch.randn(1, tokens, config.vision_config.hidden_size)
    with torch.no_grad(), FlopCounterMode(display=False) as pair_counter:
        itm_logits(model, states, ids, torch.ones_like(ids))
    return vision_counter.get_total_flops() / 1e9, pair_counter.get_total_flops() / 1e9


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def tiny_section(tmp: Path, frames: int, face: int) -> None:
    import torch

    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings, build_memory
    from omnieqa.models import load_model
    from omnieqa.testing import make_tiny_blip2
    from omnieqa.views import candidate_views, materialize

    torch.set_num_threads(2)
    model_dir = make_tiny_blip2(tmp / "tiny_blip2")
    episode_dir = synthetic_episode(tmp / "ep170", frames)
    episode = load_episode(episode_dir)
    model = load_model(f"blip2:local:{model_dir}", device="cpu")
    settings = ProjectionSettings(face_size=face)
    start = time.perf_counter()
    memory = build_memory(episode, model, tmp / "cache", settings, show_progress=False)
    build_s = time.perf_counter() - start
    memory.score(QUESTIONS[0])  # first question: reads the memory from disk once
    with_memory = median_seconds(lambda: [memory.score(q) for q in QUESTIONS], 3) / len(QUESTIONS)
    memory.score(QUESTIONS[0], shortlist=SHORTLIST)  # its first question derives the ITC image features once
    shortlisted = median_seconds(lambda: [memory.score(q, shortlist=SHORTLIST) for q in QUESTIONS], 3) / len(QUESTIONS)

    def recompute(question: str) -> None:
        views = materialize(episode, candidate_views(episode), face)
        model.score(model.encode(views), [question])

    recompute_s = median_seconds(lambda: recompute(QUESTIONS[1]), 3)
    n = len(memory.views)
    print(f"1. tiny BLIP-2 (test architecture), {frames} frames x 6 = {n} candidates, {face}px faces, CPU")
    print(f"   {'per question, recomputing everything':44s} {recompute_s * 1000:10.1f} ms")
    print(f"   {'per question, with the memory':44s} {with_memory * 1000:10.1f} ms")
    print(f"   {f'per question, shortlist={SHORTLIST} (ITC, ITM on {SHORTLIST})':44s} {shortlisted * 1000:10.1f} ms"
          f"  ({with_memory / shortlisted:.1f}x faster than ITM on all {len(memory.views)})")
    print(f"   {'ratio':44s} {recompute_s / with_memory:10.1f} x")
    print(f"   building the memory once: {build_s:.1f} s")
    reopen_section(episode, model, tmp / "cache", settings, memory.key)
    rss = {k: peak_rss_mb(synthetic_episode(tmp / f"rss{k}", k), model_dir, tmp / f"cache{k}", face)
           for k in (frames, 2 * frames)}
    print(f"\n2. peak RSS of ingest (fresh process): {frames} frames {rss[frames]:.0f} MB, "
          f"{2 * frames} frames {rss[2 * frames]:.0f} MB (ratio {rss[2 * frames] / rss[frames]:.2f})")
    disk = memory.disk_bytes()
    real_view = 677 * 1408 * 2 + 768 * 4
    print(f"\n3. memory on disk: {disk / 1e6:.2f} MB for {n} views of the tiny model ({disk / n / 1e3:.1f} kB/view);"
          f" the real model keeps 677 x 1408 fp16 + 768 fp32 = {real_view / 1e6:.2f} MB/view, "
          f"{real_view * n / 1e9:.2f} GB for {n} views")


def reopen_section(episode, model, cache: Path, settings, key: str) -> None:
    from omnieqa.memory import build_memory

    manifest = next((cache / key / "episodes").glob("*.json"))

    def reopen() -> None:
        build_memory(episode, model, cache, settings, show_progress=False)

    def rehash_all() -> None:
        manifest.unlink()  # no records: every frame is read and hashed
        reopen()

    time.sleep(2.5)  # records are trusted from one timestamp resolution after the frames were last changed
    reopen()  # re-records the frames hashed within that resolution of their writing
    trusted_s = median_seconds(reopen, 5)
    rehash_s = median_seconds(rehash_all, 5)
    size = sum(f.path.stat().st_size for f in episode.frames)
    print(f"   re-opening the complete memory ({len(episode)} frames, {size / 1e6:.1f} MB of JPEG):")
    print(f"   {'  hash records trusted by the stat rule':44s} {trusted_s * 1000:10.1f} ms")
    print(f"   {'  every frame hashed again':44s} {rehash_s * 1000:10.1f} ms")
    print(f"   {'  ratio':44s} {rehash_s / trusted_s:10.1f} x")


def flops_section() -> None:
    vision_g, pair_g = real_size_flops()
    print("\n4. real-size blip2-itm-vit-g-coco, FLOPs (FlopCounterMode, meta device, 12 text tokens)")
    print(f"   vision encoder per view (ViT-g/14, 364 px)  {vision_g:10.1f} GFLOP")
    print(f"   Q-Former + ITM per view-question pair       {pair_g:10.1f} GFLOP")
    print(f"   expected ratio recompute / memory per question = (vision + pair) / pair = "
          f"{(vision_g + pair_g) / pair_g:.1f} x")
    print(f"   per question over 1020 candidates: memory {1020 * pair_g / 1e3:.1f} TFLOP, "
          f"recompute {1020 * (vision_g + pair_g) / 1e3:.1f} TFLOP")


def gpu_section(tmp: Path, views: int, arch: str) -> None:
    import torch

    from omnieqa.models import load_model
    from omnieqa.testing import make_real_size_blip2, make_tiny_blip2

    device = "cuda" if torch.cuda.is_available() else "cpu"
    folder = make_tiny_blip2(tmp / "gpu_tiny") if arch == "tiny" else \
        make_real_size_blip2(tmp / "real_size", torch.float16)
    model = load_model(f"blip2:local:{folder}", device=device)
    rng = np.random.default_rng(0)
    pixels = [rng.integers(0, 256, (512, 512, 3), dtype=np.uint8) for _ in range(16)]
    batch = [pixels[i % 16] for i in range(views)]

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    model.encode(batch[:8])
    sync()
    start = time.perf_counter()
    features = model.encode(batch)
    sync()
    build_s = time.perf_counter() - start
    prepared = model.prepare(features)
    model.score(prepared, QUESTIONS[:1])
    sync()
    per_q = {}
    for precision in ("highest", "high"):  # full fp32 (LAVIS) and TF32 matmuls
        model.matmul_precision = precision
        per_q[precision] = median_seconds(lambda: (model.score(prepared, [QUESTIONS[1]]), sync()), 5)
    short = median_seconds(lambda: (model.score(prepared, [QUESTIONS[1]], shortlist=SHORTLIST), sync()), 5)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else float("nan")
    name = torch.cuda.get_device_name() if device == "cuda" else "CPU"
    print(f"\n5. {arch} architecture, random weights, {model.dtype} vision, {views} views on {name}")
    print(f"   build the memory (vision encoder + embeddings)  {build_s:8.2f} s")
    for precision, seconds in per_q.items():
        print(f"   per question, Q-Former matmuls {precision:8s}      {seconds:8.3f} s  (target <= 0.5 s on one H100)")
    print(f"   per question, shortlist={SHORTLIST} (ITC + ITM), high     {short:8.3f} s")
    print(f"   peak GPU memory {peak:.1f} GiB")


def selector_section(n: int = 1020, dim: int = 768, k: int = 5, repeats: int = 200) -> None:
    from omnieqa.selection import dags, mmr, top_k

    rng = np.random.default_rng(0)
    emb = rng.normal(size=(n, dim))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    probability = rng.beta(0.5, 4.0, n)
    near_duplicates = np.repeat(emb[:4], n // 4, axis=0) + 1e-3 * rng.normal(size=(n, dim))
    cases = [("DAGS, no fallback", lambda: dags(probability, emb, k)),
             ("DAGS, near-duplicates (relaxed/low/fill)", lambda: dags(probability, near_duplicates, k)),
             ("DAGS, nothing above gamma (uniform)", lambda: dags(probability * 0.01, emb, k)),
             ("MMR, lambda 0.5", lambda: mmr(probability, emb, k)),
             ("Top-K", lambda: top_k(probability, k))]
    print(f"\n6. selectors over {n} candidates, {dim}-d embeddings, K={k} (median of {repeats})")
    for name, fn in cases:
        fn()
        print(f"   {name:44s} {median_seconds(fn, repeats) * 1e6:10.1f} us")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=170)
    parser.add_argument("--face", type=int, default=128)
    parser.add_argument("--gpu", action="store_true", help="run section 5 (real-size architecture)")
    parser.add_argument("--gpu-views", type=int, default=1020)
    parser.add_argument("--gpu-arch", choices=["real", "tiny"], default="real")
    parser.add_argument("--skip-tiny", action="store_true")
    args = parser.parse_args()
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    selector_section()
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_tiny:
            tiny_section(Path(tmp), args.frames, args.face)
            flops_section()
        if args.gpu:
            gpu_section(Path(tmp), args.gpu_views, args.gpu_arch)
        else:
            import torch

            print("\n5. GPU section skipped (--gpu)" + ("" if torch.cuda.is_available() else "; no CUDA device here"))


if __name__ == "__main__":
    main()
