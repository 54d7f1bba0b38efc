"""Pipelined ingest against its slowest stage run alone, in one run (goal: pipeline >= 0.9x the slowest stage).

    python benchmarks/ingest.py                  # CPU: lite and the tiny BLIP-2, two thread budgets each
    python benchmarks/ingest.py --gpu            # also the real-size BLIP-2 architecture on the GPU

For each model, on the same synthetic episode (equirectangular JPEGs, no two frames equal) and in the same
process: each stage alone (decode in the engine's worker threads; project in them from decoded frames; encode on
the main thread from projected views, in the engine's chunks), then the serial ingest (`memory.build_memory`:
decode, project, encode one chunk after the other) and the pipelined local engine, each into a fresh cache. Each
is run `--repeat` times, interleaved, and its best kept (a shared machine's other load only ever slows a run
down). Prints frames/s of each and the pipeline's ratio to the slowest stage and to serial.

Two thread budgets, because on a CPU the stages share the cores:
- "whole machine": the model has every core (torch and ONNX Runtime threads = cores) and so do the decode
  threads, as `omnieqa ingest` runs; each stage alone has the whole machine too. The pipeline then cannot beat
  (model CPU time + decode and projection CPU time) / cores, so its ratio is below 1 by the share of the CPU
  that decoding and projection take: near 1 when the model dominates (lite, a real BLIP-2), far below it for a
  model as cheap as its decoding (the tiny BLIP-2).
- "partitioned": the cores are split, `--model-threads` for the model and the rest for decoding and projection,
  and each stage alone is measured with the threads it has in the pipeline; decoding and projection, done by
  the same threads, count as one stage (their rates combined: 1 / (1/decode + 1/project)). This ratio says how
  well the pipeline overlaps its stages (what it loses to queues, hand-offs and contention), not that it
  matches a model that has the whole machine.
With `--gpu` the model has its own device, the case the pipeline is for: decoding runs on the CPU threads,
projection and the model on the GPU.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from selection_latency import synthetic_episode  # noqa: E402


def _rate(frames: int, seconds: float) -> float:
    return frames / seconds if seconds else float("inf")


def measure(spec: str, episode_dir: Path, face: int, device: str, workers: int, batch_frames: int,
            repeat: int) -> dict:
    """Best frames/s of each stage alone, the serial build and the pipeline, with the current torch threads."""
    from omnieqa.engines import plan_memories
    from omnieqa.engines.local import LocalEngine
    from omnieqa.engines.work import decode, device_projection, project, project_on_device
    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings, build_memory, split_per_frame
    from omnieqa.models import load_model

    model = load_model(spec, device=device)  # ONNX Runtime (lite) takes torch's thread count as it loads
    episode = load_episode(episode_dir)
    settings = ProjectionSettings("cube", face).resolved(episode)
    frames = list(episode.frames)
    n = len(frames)
    on_device = device_projection("auto", device)
    model.encode([project(decode(frames[0], settings), settings)[0]])  # warm-up: kernels, caches
    rates: dict[str, float] = {}

    def best(name: str, rate: float) -> None:
        rates[name] = max(rates.get(name, 0.0), rate)

    for _ in range(repeat):
        with ThreadPoolExecutor(workers) as pool:
            t0 = time.perf_counter()
            images = list(pool.map(lambda f: decode(f, settings), frames))
            best("decode", _rate(n, time.perf_counter() - t0))
            t0 = time.perf_counter()
            if on_device:
                views = [project_on_device(images[i:i + batch_frames], settings, model.device)
                         for i in range(0, n, batch_frames)]
            else:
                per_frame = list(pool.map(lambda im: project(im, settings), images))
                views = [[v for fv in per_frame[i:i + batch_frames] for v in fv] for i in range(0, n, batch_frames)]
            best("project", _rate(n, time.perf_counter() - t0))
        del images
        t0 = time.perf_counter()
        for chunk in views:
            split_per_frame(model.encode(chunk), len(chunk) // 6, model.feature_keys)
        best("encode", _rate(n, time.perf_counter() - t0))
        del views
        with tempfile.TemporaryDirectory() as cache:
            t0 = time.perf_counter()
            build_memory(episode, model, Path(cache) / "serial", settings, batch_frames=batch_frames,
                         show_progress=False)
            best("serial", _rate(n, time.perf_counter() - t0))
            engine = LocalEngine(model, batch_frames=batch_frames, workers=workers)
            plans = plan_memories([episode], model, Path(cache) / "piped", [settings])
            best("pipeline", engine.encode(plans).frames_per_second)
    return rates


def measure_with(threads: int, *args) -> dict:
    """`measure` with `threads` torch threads (the model's budget), restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return measure(*args)
    finally:
        torch.set_num_threads(before)


def print_rates(name: str, n: int, rates: dict, shared_threads: bool = False) -> float:
    """Print the rates and the pipeline's ratio to its slowest stage; with `shared_threads` decoding and
    projection count as one stage, since the same threads do both (the partitioned budget)."""
    stages = {k: rates[k] for k in ("decode", "project", "encode")}
    if shared_threads:
        stages = {"decode+project": 1 / (1 / stages.pop("decode") + 1 / stages.pop("project")), **stages}
    slowest = min(stages, key=stages.get)
    ratio = rates["pipeline"] / stages[slowest]
    print(f"{name}: {n} frames, frames/s  " + "  ".join(f"{k} {v:.2f}" for k, v in rates.items()))
    print(f"  pipeline / slowest stage ({slowest} alone): {ratio:.2f}x (goal >= 0.9)   "
          f"pipeline / serial: {rates['pipeline'] / rates['serial']:.2f}x")
    return ratio


def main() -> None:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 2
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48,
                        help="six chunks: filling and draining the pipeline weigh about as in a long episode")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each measurement; the best is kept")
    parser.add_argument("--width", type=int, default=1024, help="equirectangular frame width in px")
    parser.add_argument("--model-threads", type=int, default=max(1, cores // 2),
                        help="the model's threads when the cores are partitioned (the rest decode)")
    parser.add_argument("--gpu", action="store_true", help="also the real-size BLIP-2 on cuda")
    args = parser.parse_args()
    from omnieqa.testing import make_real_size_blip2, make_tiny_blip2

    decoders = max(1, cores - args.model_threads)
    budgets = [("whole machine", f"model {cores} threads, {cores} decode threads", cores, cores, False),
               ("partitioned", f"model {args.model_threads} threads, {decoders} decode threads; each stage alone "
                               "with the same", args.model_threads, decoders, True)]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episode = synthetic_episode(tmp / "episode", args.frames, args.width)
        face = args.width // 4
        print(f"{cores} cores, {face} px faces, best of {args.repeat}")
        tiny = make_tiny_blip2(tmp / "tiny")
        for name, spec in (("lite (cpu)", "lite"), ("tiny BLIP-2 (cpu)", f"blip2:local:{tiny}")):
            for budget, detail, threads, workers, shared in budgets:
                print_rates(f"{name}, {budget} ({detail})", args.frames,
                            measure_with(threads, spec, episode, face, "cpu", workers, 8, args.repeat), shared)
        if args.gpu:
            import torch

            real = make_real_size_blip2(tmp / "real", dtype=torch.float16)
            gpu_episode = synthetic_episode(tmp / "episode_gpu", 4 * args.frames, 2048)
            print_rates(f"real-size BLIP-2 (cuda, fp16; {cores} decode threads)", 4 * args.frames,
                        measure(f"blip2:local:{real}", gpu_episode, 512, "cuda", cores, 16, args.repeat))


if __name__ == "__main__":
    main()
