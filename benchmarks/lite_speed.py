"""`lite`'s cost against its two references, measured in one run on this machine.

    python benchmarks/lite_speed.py [--frames 12] [--repeats 3]

1. Ingest: lite's whole cost per cube face (JPEG decode, projection, preprocessing, every forward: what
   `omnieqa ingest --model lite` does at lite's input size, the ONNX export and class-name cache already made)
   against one eager EfficientNet-Lite0 forward at 224 px (torch, batches of 8, per view; and batch 1). Goal: at
   most 0.5.
2. Start-up: `omnieqa select EPISODE Q --model lite --no-ingest` on an existing memory (a fresh process each
   time) against `python -c "import torch, transformers"`. Goal: at most 1.5.
3. One thread, per view: eager torch at 224 px against lite's image model (int8 ONNX Runtime at lite's input
   size), the fp32 export it was quantised from, and lite's whole ingest (section 1's build, one thread): on a
   loaded machine two-thread torch loses time to its threads waiting for each other, which flatters section 1's
   ratio; one thread shows the kernels' own difference. Forwards in batches of 8.
Medians of --repeats runs, wall clock and CPU time (user + sys) both: on a shared machine the CPU-time ratio is
the steadier one.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
REFERENCE_SIZE = 224  # the goal's reference: one eager forward at EfficientNet-Lite0's own resolution


def timed(fn) -> tuple[float, float]:
    """(wall s, CPU s of this process) of fn()."""
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    fn()
    r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def timed_process(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s) of a child process."""
    r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    r1, t1 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def median_pair(samples: list[tuple[float, float]]) -> tuple[float, float]:
    return statistics.median(s[0] for s in samples), statistics.median(s[1] for s in samples)


def make_episode(folder: Path, n: int) -> Path:
    frames = sorted((REPO / "examples" / "sample_episode").glob("*.jpg"))
    folder.mkdir(parents=True)
    for i in range(n):
        (folder / f"{i:03d}.jpg").write_bytes(frames[i % len(frames)].read_bytes() + bytes([i % 256]))  # distinct
    return folder


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)

    import torch

    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings, build_memory
    from omnieqa.models.lite import LiteRelevance
    from omnieqa.models.lite_vision import HEAD, OnnxModel, torch_model

    tmp = Path(tempfile.mkdtemp())
    cache = tmp / "cache"
    env = {**os.environ, "OMNIEQA_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    os.environ["OMNIEQA_CACHE"] = str(cache)
    episode = load_episode(make_episode(tmp / "episode", args.frames))
    views = 6 * args.frames
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; {args.frames} frames of "
          f"{episode.size[0]}x{episode.size[1]} ({views} cube faces of {episode.size[0] // 4} px)")

    eager = torch_model("cpu").net  # EfficientNet-Lite0's own forward (mean pooling), not lite's GeM head
    x8, x1 = (torch.randn(n, 3, REFERENCE_SIZE, REFERENCE_SIZE) for n in (8, 1))
    with torch.inference_mode():
        eager(x8)
        eager8 = median_pair([timed(lambda: eager(x8)) for _ in range(args.repeats * 2)])
        eager1 = median_pair([timed(lambda: eager(x1)) for _ in range(args.repeats * 4)])
    per8 = (eager8[0] / 8, eager8[1] / 8)

    model = LiteRelevance(device="cpu", cache_dir=cache)
    model.encode([torch.zeros(64, 64, 3, dtype=torch.uint8).numpy()])  # the ONNX export, before any timing
    runs = []
    for r in range(args.repeats):
        runs.append(timed(lambda: build_memory(episode, model, cache / f"run{r}", ProjectionSettings(),
                                               show_progress=False)))
    ingest = median_pair(runs)
    per_view = (ingest[0] / views, ingest[1] / views)
    print(f"\n1. ingest, per cube face ({model.input_size} px input)   wall ms    CPU ms")
    print(f"   eager Lite0 forward at 224, batch 8    {per8[0] * 1e3:8.1f}  {per8[1] * 1e3:8.1f}")
    print(f"   eager Lite0 forward at 224, batch 1    {eager1[0] * 1e3:8.1f}  {eager1[1] * 1e3:8.1f}")
    print(f"   lite's whole ingest ({type(model.vision).__name__:>9})         {per_view[0] * 1e3:7.1f}  "
          f"{per_view[1] * 1e3:8.1f}")
    print(f"   ratio to the batch-8 forward           {per_view[0] / per8[0]:8.2f}  {per_view[1] / per8[1]:8.2f}"
          "   (goal <= 0.5)")
    print(f"   ratio to the batch-1 forward           {per_view[0] / eager1[0]:8.2f}  {per_view[1] / eager1[1]:8.2f}")

    omnieqa = str(Path(sys.executable).with_name("omnieqa"))
    build_memory(episode, model, cache, ProjectionSettings(), show_progress=False)
    select = [omnieqa, "select", str(episode.root), "Where is the sofa?", "--model", "lite", "--no-ingest",
              "--cache", str(cache), "-q"]
    imports = [sys.executable, "-c", "import torch, transformers"]
    timed_process(imports, env)
    pairs = [(timed_process(imports, env), timed_process(select, env)) for _ in range(args.repeats)]
    ref, sel = median_pair([p[0] for p in pairs]), median_pair([p[1] for p in pairs])
    print("\n2. start-up                              wall s     CPU s")
    print(f"   python -c 'import torch, transformers' {ref[0]:7.2f}  {ref[1]:8.2f}")
    print(f"   omnieqa select --model lite --no-ingest {sel[0]:6.2f}  {sel[1]:8.2f}")
    print(f"   ratio                                  {sel[0] / ref[0]:7.2f}  {sel[1] / ref[1]:8.2f}   (goal <= 1.5)")

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    int8 = OnnxModel(model.vision.path, threads=1)
    fp32 = OnnxModel(next(p for p in (cache / "lite").glob(f"*-{model.input_size}px-{HEAD}.onnx")), threads=1)
    lite_x8 = torch.randn(8, 3, model.input_size, model.input_size)
    single = LiteRelevance(device="cpu", cache_dir=cache)  # its ONNX Runtime session takes torch's one thread
    single.vision
    with torch.inference_mode():
        eager(x8), int8(lite_x8), fp32(lite_x8)
        one = [median_pair([timed(lambda: fn(x)) for _ in range(args.repeats * 2)])
               for fn, x in ((eager, x8), (int8, lite_x8), (fp32, lite_x8))]
        whole = median_pair([timed(lambda: build_memory(episode, single, cache / f"one{r}", ProjectionSettings(),
                                                        show_progress=False)) for r in range(args.repeats)])
    torch.set_num_threads(threads)
    one = [(wall / 8, cpu / 8) for wall, cpu in one] + [(whole[0] / views, whole[1] / views)]
    print("\n3. one thread, per view                 wall ms    CPU ms   ratio to eager (wall, CPU)")
    names = ("eager torch forward at 224 px", f"lite's int8 forward at {model.input_size} px",
             f"fp32 ONNX forward at {model.input_size} px", "lite's whole ingest")
    for name, (wall, cpu) in zip(names, one):
        print(f"   {name:<36} {wall * 1e3:8.1f}  {cpu * 1e3:8.1f}   {wall / one[0][0]:5.2f} {cpu / one[0][1]:5.2f}"
              + ("   (goal <= 0.5)" if name == names[-1] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
