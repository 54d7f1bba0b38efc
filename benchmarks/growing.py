"""A growing memory: frames streamed in batches of 8, a snapshot published after each (issue 27).

For each model (lite, and the tiny BLIP-2 of `omnieqa.testing`) it streams --frames small frames into a memory
two ways: appending (`EpisodeMemory.extended`, what the service does) and today's baseline, a `build_memory` over
all frames per snapshot. Each publish = the memory of the first n frames with its scoring features prepared.
It prints each publish's seconds and bytes read (the process's read() bytes from /proc/self/io, which count the
hashing of frames, plus the bytes of the frame files of features read back, which are memory-mapped) against
the frame count, and the mean of the last 100
publishes over the first 100 (goal: <= 1.5, flat). The one lock encoding and scoring share is the memories'
lineage lock, which an append holds while it adds the new rows: its longest hold is the longest a question can
wait for the encoder, and is printed too.

    python benchmarks/growing.py --frames 2000     # the issue's size; --frames 400 runs in minutes on 2 cores
    python benchmarks/growing.py --questions       # also questions at 1k, 5k, 20k views (growing_questions.py)
    python benchmarks/growing.py --questions --gpu # and the real-size BLIP-2 on the GPU at 1020 and 20k views
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from omnieqa.episode import load_episode
from omnieqa.images import write_image
from omnieqa.memory import EpisodeMemory, ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.store.frames import FrameStore
from omnieqa.testing import make_tiny_blip2

BATCH = 8


def read_bytes() -> int:
    """Bytes this process has read through read() so far (rchar of /proc/self/io)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise RuntimeError("/proc/self/io has no rchar")


def make_frames(folder: Path, n: int, size: tuple[int, int]) -> Path:
    """n distinct random equirectangular frames (PNG, width x height) in an episode folder."""
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True)
    for i in range(n):
        write_image(folder / f"{i:06d}.png", rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    return folder


def stream(episode, model, cache: Path, settings: ProjectionSettings, append: bool,
           reads: StoreReads) -> list[tuple[int, float, int]]:
    """(frames, seconds, bytes read: read() bytes and frame files read) of each publish while the episode's frames
    arrive BATCH at a time."""
    rows, memory = [], None
    for n in range(BATCH, len(episode) + 1, BATCH):
        prefix = replace(episode, frames=episode.frames[:n])
        t0, b0 = time.perf_counter(), read_bytes() + reads.bytes
        memory = build_memory(prefix, model, cache, settings, show_progress=False, base=memory if append else None)
        memory.scoring_features()
        memory.disk_bytes()
        rows.append((n, time.perf_counter() - t0, read_bytes() + reads.bytes - b0))
    return rows


class Timed:
    """Calls `hook(seconds, *args)` after every call of `cls.name` while entered (to time or count its calls)."""

    def __init__(self, cls, name: str, hook):
        self.cls, self.name, self.hook, self.inner = cls, name, hook, getattr(cls, name)

    def __enter__(self):
        def timed(obj, *args):
            start = time.perf_counter()
            try:
                return self.inner(obj, *args)
            finally:
                self.hook(time.perf_counter() - start, obj, *args)

        setattr(self.cls, self.name, timed)
        return self

    def __exit__(self, *exc):
        setattr(self.cls, self.name, self.inner)


class StoreReads:
    """Bytes of the frame files `FrameStore.read` has read while entered (memory-mapped: /proc/self/io misses
    them)."""

    def __init__(self):
        self.bytes = 0
        self._timed = Timed(FrameStore, "read", self._count)

    def _count(self, _seconds, store, frame_hash, *_):
        self.bytes += store.path(frame_hash).stat().st_size

    def __enter__(self):
        self._timed.__enter__()
        return self

    def __exit__(self, *exc):
        self._timed.__exit__(*exc)


def report(name: str, rows: list[tuple[int, float, int]], every: int) -> None:
    for n, seconds, nbytes in rows[::every]:
        print(f"  {name:10s} frames {n:6d}  {seconds * 1000:8.1f} ms  {nbytes / 1e6:9.3f} MB read")
    k = min(100, len(rows) // 2)
    first, last = np.mean([r[1] for r in rows[:k]]), np.mean([r[1] for r in rows[-k:]])
    first_b, last_b = np.mean([r[2] for r in rows[:k]]), np.mean([r[2] for r in rows[-k:]])
    print(f"  {name:10s} last {k} / first {k} publishes: {last / first:.2f}x seconds "
          f"({first * 1000:.1f} -> {last * 1000:.1f} ms), {last_b / max(first_b, 1):.2f}x bytes read "
          f"({first_b / 1e6:.3f} -> {last_b / 1e6:.3f} MB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--size", default="256x128", help="frame width x height")
    parser.add_argument("--models", default="lite,tiny-blip2")
    parser.add_argument("--no-baseline", action="store_true", help="skip the rebuild-per-snapshot baseline")
    parser.add_argument("--questions", action="store_true", help="also per-question latency at 1k, 5k and 20k "
                        "views (benchmarks/growing_questions.py)")
    parser.add_argument("--gpu", action="store_true", help="with --questions: the real-size BLIP-2 on the GPU")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp, StoreReads() as reads:
        tmp = Path(tmp)
        episode = load_episode(make_frames(tmp / "episode", args.frames, (width, height)))
        specs = {"lite": "lite", "tiny-blip2": f"blip2:local:{make_tiny_blip2(tmp / 'blip2')}"}
        settings = ProjectionSettings(face_size=width // 4)
        every = max(1, args.frames // BATCH // 10)
        for name in args.models.split(","):
            model = load_model(specs[name], device="cpu")
            print(f"{name}: {args.frames} frames of {width}x{height}, {BATCH} per publish, faces of {width // 4} px")
            holds = []  # `_grown_lineage` runs under the lineage lock
            with Timed(EpisodeMemory, "_grown_lineage", lambda seconds, *_: holds.append(seconds)):
                report("append", stream(episode, model, tmp / f"append-{name}", settings, True, reads), every)
            print(f"  {name:10s} lineage lock held per append: mean {np.mean(holds) * 1000:.2f} ms, "
                  f"longest {max(holds) * 1000:.2f} ms")
            if not args.no_baseline:  # in a cache of its own, so it encodes each frame once as well
                report("rebuild", stream(episode, model, tmp / f"rebuild-{name}", settings, False, reads), every)
        if args.questions:
            from growing_questions import cpu_section, gpu_section

            cpu_section(tmp / "questions", [1000, 5000, 20000], 7)
            if args.gpu:
                gpu_section(tmp / "questions", [1020, 20000], "real", 7)


if __name__ == "__main__":
    main()
