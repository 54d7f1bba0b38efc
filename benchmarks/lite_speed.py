"""`lite`'s cost against its two references, measured in one run on this machine.

    python benchmarks/lite_speed.py [--frames 12] [--repeats 5]

1. Ingest: lite's whole cost per cube face (JPEG decode, projection, preprocessing, every forward: what
   `omnieqa ingest --model lite` does at lite's input size, the ONNX export and class-name cache already made)
   against one eager EfficientNet-Lite0 forward at 224 px (torch, batches of 8, per view; and batch 1), each
   measured in a fresh process. Goal: at most 0.5. Also against the same forward with glibc keeping freed memory
   (mallopt: mmap and trim thresholds 1 GB), as jemalloc or tcmalloc do: with glibc's defaults eager torch hands
   its large activations (up to 38 MB at batch 8) back to the system after each forward and faults them in
   again (the minor page faults per forward are printed), while ONNX Runtime keeps its own arena. How warm the allocator is also depends
   on what the process ran before (a 448 px forward raises glibc's adaptive thresholds), which is why the
   references run in processes of their own.
2. One thread, per view: eager torch at 224 px (fresh processes, as in 1, with and without freed memory kept)
   against lite's image model (int8 ONNX Runtime at lite's input size), the fp32 export it was quantised from,
   and lite's whole ingest (section 1's build, one thread): on a loaded machine two-thread torch loses time to
   its threads waiting for each other, which flatters section 1's ratio; one thread shows the kernels' own
   difference. Forwards in batches of 8.
Medians of --repeats runs, wall clock and CPU time (user + sys) both: on a shared machine the CPU-time ratio is
the steadier one. In section 1 each repeat times the references and lite back to back, and the ratio printed
is the median of the repeats' own ratios. The start-up of a `select` is measured by `benchmarks/startup.py`.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Sequence

REPO = Path(__file__).resolve().parent.parent
REFERENCE_SIZE = 224  # the goal's reference: one eager forward at EfficientNet-Lite0's own resolution
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
REFERENCE_ROWS = (("8", "eager Lite0 forward at 224, batch 8"), ("1", "eager Lite0 forward at 224, batch 1"),
                  ("8 kept", "the same, batch 8, freed memory kept"))
RATIO_NAMES = {"8": "the batch-8 forward", "1": "the batch-1 forward", "8 kept": "batch 8, freed memory kept"}


def timed(fn) -> tuple[float, float]:
    """(wall s, CPU s of this process) of fn()."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    fn()
    r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def median_pair(samples: list[tuple[float, float]]) -> tuple[float, float]:
    return statistics.median(s[0] for s in samples), statistics.median(s[1] for s in samples)


def median_ratio(samples: list[tuple[float, float]], references: list[tuple[float, float]]) -> tuple[float, float]:
    """The median over repeats of each repeat's own ratio to its reference, wall clock and CPU time."""
    return median_pair([(a[0] / b[0], a[1] / b[1]) for a, b in zip(samples, references)])


def per(sample: tuple[float, float], n: int) -> tuple[float, float]:
    """A (wall, CPU) sample divided by the n views it covered."""
    return sample[0] / n, sample[1] / n


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse (mmap and trim thresholds 1 GB), as jemalloc or tcmalloc do; False
    where the C library has no mallopt or refuses."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError, TypeError):
        return False


def eager_child(threads: int, keep_freed: bool, views: int, batches: Sequence[int]) -> None:
    """In a child process: print {"8": [wall, CPU], "faults 8": ..., ...}, for each batch size in `batches` the
    seconds per view of the eager forward at 224 px over `views` views, and its minor page faults per forward."""
    if keep_freed and not keep_freed_memory():
        raise SystemExit("mallopt is not available here")
    import torch

    from omnieqa.models.lite_vision import torch_model

    torch.set_num_threads(threads)
    eager = torch_model("cpu").net  # EfficientNet-Lite0's own forward (mean pooling), not lite's GeM head
    out = {}
    with torch.inference_mode():
        for batch in batches:
            x = torch.randn(batch, 3, REFERENCE_SIZE, REFERENCE_SIZE)
            eager(x), eager(x)
            calls = max(1, views // batch)
            faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            out[str(batch)] = per(timed(lambda: [eager(x) for _ in range(calls)]), calls * batch)
            out[f"faults {batch}"] = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / calls
    print(json.dumps(out))


def eager_references(threads: int, views: int, env: dict, batches: Sequence[int] = (8, 1)) -> dict:
    """The eager forward's (wall, CPU) seconds per view on `threads` threads, each measured in a fresh process:
    "8", "1" (each batch of `batches`) with glibc's default allocator, "8 kept" with freed memory kept
    (`keep_freed_memory`; absent where that cannot be done), and "faults <key>", the minor page faults per
    forward of each."""
    refs = {}
    for keep_freed in (False, True):
        cmd = [sys.executable, __file__, "--eager-child", str(threads), "--frames", str(views // 6), "--batches",
               ",".join(map(str, (8,) if keep_freed else batches))]
        run = subprocess.run(cmd + ["--keep-freed"] * keep_freed, env=env, capture_output=True, text=True)
        if run.returncode and keep_freed:
            continue
        if run.returncode:
            raise RuntimeError(f"the eager reference failed:\n{run.stderr}")
        measured = json.loads(run.stdout.splitlines()[-1])
        if keep_freed:
            refs["8 kept"], refs["faults 8 kept"] = tuple(measured["8"]), measured["faults 8"]
        else:
            refs.update(measured)
    return refs


def make_episode(folder: Path, n: int) -> Path:
    frames = sorted((REPO / "examples" / "sample_episode").glob("*.jpg"))
    folder.mkdir(parents=True)
    for i in range(n):
        (folder / f"{i:03d}.jpg").write_bytes(frames[i % len(frames)].read_bytes() + bytes([i % 256]))  # distinct
    return folder


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--eager-child", type=int, metavar="THREADS", help=argparse.SUPPRESS)
    parser.add_argument("--keep-freed", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--batches", default="8,1", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.eager_child:
        eager_child(args.eager_child, args.keep_freed, 6 * args.frames, [int(b) for b in args.batches.split(",")])
        return 0

    import torch

    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings, build_memory
    from omnieqa.models.lite import LiteRelevance
    from omnieqa.models.lite_vision import HEAD, OnnxModel

    tmp = Path(tempfile.mkdtemp())
    cache = tmp / "cache"
    env = {**os.environ, "OMNIEQA_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    os.environ["OMNIEQA_CACHE"] = str(cache)
    episode = load_episode(make_episode(tmp / "episode", args.frames))
    views = 6 * args.frames
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.frames} frames of "
          f"{episode.size[0]}x{episode.size[1]} ({views} cube faces of {episode.size[0] // 4} px)")

    model = LiteRelevance(device="cpu", cache_dir=cache)
    model.encode([torch.zeros(64, 64, 3, dtype=torch.uint8).numpy()])  # the ONNX export, before any timing
    # Each repeat measures the eager references in fresh processes (so what ran before in this one cannot warm or
    # cool their allocator) and lite's ingest right after: a change of the machine's load moves both sides of
    # that repeat's ratios together.
    refs, ingest = [], []
    for r in range(args.repeats):
        refs.append(eager_references(torch.get_num_threads(), views, env))
        ingest.append(per(timed(lambda: build_memory(episode, model, cache / f"run{r}", ProjectionSettings(),
                                                     show_progress=False)), views))
    rows = [(key, name) for key, name in REFERENCE_ROWS if all(key in ref for ref in refs)]
    print(f"\n1. ingest, per cube face ({model.input_size} px input)    wall ms    CPU ms   page faults per forward")
    for key, name in rows:
        wall, cpu = median_pair([ref[key] for ref in refs])
        faults = statistics.median(ref[f"faults {key}"] for ref in refs)
        print(f"   {name:<39} {wall * 1e3:7.1f}  {cpu * 1e3:8.1f}   {faults:10.0f}")
    wall, cpu = median_pair(ingest)
    print(f"   {'lite' + chr(39) + 's whole ingest (' + type(model.vision).__name__ + ')':<39} {wall * 1e3:7.1f}  "
          f"{cpu * 1e3:8.1f}")
    for key, name in rows:
        wall, cpu = median_ratio(ingest, [ref[key] for ref in refs])
        print(f"   ratio to {RATIO_NAMES[key]:<30} {wall:7.2f}  {cpu:8.2f}" + ("   (goal <= 0.5)" if key == "8" else ""))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    int8 = OnnxModel(model.vision.path, threads=1)
    fp32 = OnnxModel(next(p for p in (cache / "lite").glob(f"*-{model.input_size}px-{HEAD}.onnx")), threads=1)
    lite_x8 = torch.randn(8, 3, model.input_size, model.input_size)
    single = LiteRelevance(device="cpu", cache_dir=cache)  # its ONNX Runtime session takes torch's one thread
    single.vision
    with torch.inference_mode():
        int8(lite_x8), fp32(lite_x8)
        forwards = [median_pair([per(timed(lambda: fn(lite_x8)), 8) for _ in range(args.repeats * 2)])
                    for fn in (int8, fp32)]
        whole = median_pair([per(timed(lambda: build_memory(episode, single, cache / f"one{r}",
                                                            ProjectionSettings(), show_progress=False)), views)
                             for r in range(args.repeats)])
    torch.set_num_threads(threads)
    one_refs = [eager_references(1, views, env, batches=(8,)) for _ in range(args.repeats)]
    eager1 = median_pair([ref["8"] for ref in one_refs])
    rows = [("eager torch forward at 224 px", eager1)]
    if all("8 kept" in ref for ref in one_refs):
        rows.append(("the same, freed memory kept", median_pair([ref["8 kept"] for ref in one_refs])))
    rows += [(f"lite's int8 forward at {model.input_size} px", forwards[0]),
             (f"fp32 ONNX forward at {model.input_size} px", forwards[1]), ("lite's whole ingest", whole)]
    print("\n2. one thread, per view (batches of 8)   wall ms    CPU ms   ratio to eager (wall, CPU)")
    for name, (wall, cpu) in rows:
        print(f"   {name:<37} {wall * 1e3:8.1f}  {cpu * 1e3:8.1f}   {wall / eager1[0]:5.2f} {cpu / eager1[1]:5.2f}"
              + ("   (goal <= 0.5)" if name == rows[-1][0] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
