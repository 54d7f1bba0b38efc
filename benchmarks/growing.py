"""A growing memory: frames streamed in batches of 8, a snapshot published after each (issue 27).

For each model (lite, and the tiny BLIP-2 of `omnieqa.testing`) it streams --frames small frames into a memory
two ways: appending (`EpisodeMemory.extended`, what the service does) and today's baseline, a `build_memory` over
all frames per snapshot. Each publish = the memory of the first n frames with its scoring features prepared.
It prints each publish's seconds and bytes read (the process's read() bytes from /proc/self/io, which count the
hashing of frames and any feature files read back) against the frame count, and the mean of the last 100
publishes over the first 100 (goal: <= 1.5, flat).

    python benchmarks/growing.py --frames 2000     # the issue's size; --frames 400 runs in minutes on 2 cores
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
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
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


def stream(episode, model, cache: Path, settings: ProjectionSettings, append: bool) -> list[tuple[int, float, int]]:
    """(frames, seconds, bytes read) of each publish while the episode's frames arrive BATCH at a time."""
    rows, memory = [], None
    for n in range(BATCH, len(episode) + 1, BATCH):
        prefix = replace(episode, frames=episode.frames[:n])
        t0, b0 = time.perf_counter(), read_bytes()
        memory = build_memory(prefix, model, cache, settings, show_progress=False, base=memory if append else None)
        memory.scoring_features()
        memory.disk_bytes()
        rows.append((n, time.perf_counter() - t0, read_bytes() - b0))
    return rows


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
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episode = load_episode(make_frames(tmp / "episode", args.frames, (width, height)))
        specs = {"lite": "lite", "tiny-blip2": f"blip2:local:{make_tiny_blip2(tmp / 'blip2')}"}
        settings = ProjectionSettings(face_size=width // 4)
        every = max(1, args.frames // BATCH // 10)
        for name in args.models.split(","):
            model = load_model(specs[name], device="cpu")
            print(f"{name}: {args.frames} frames of {width}x{height}, {BATCH} per publish, faces of {width // 4} px")
            report("append", stream(episode, model, tmp / f"append-{name}", settings, True), every)
            if not args.no_baseline:  # in a cache of its own, so it encodes each frame once as well
                report("rebuild", stream(episode, model, tmp / f"rebuild-{name}", settings, False), every)


if __name__ == "__main__":
    main()
