"""Frames per second of ingest: the local engine against Ray with 1 and 2 actors, and Ray's fixed overhead.

    python benchmarks/scale.py                    # lite on this machine's CPUs, a local Ray on 127.0.0.1
    python benchmarks/scale.py --model blip2:local:<folder> --frames 64

All in one process on the same synthetic episode, each run into a fresh cache: the local engine (model loaded
once beforehand, as `omnieqa ingest` does), then Ray with 1 and 2 actors (each run describes the model in a task,
as `omnieqa ingest --engine ray` plans with it, starts its actor pool, which loads the model, then decodes in
tasks and encodes in the actors). Each time includes planning the memory (hashing the frames). Ray's fixed
overhead is the time of `ray.init` plus a Ray run of a single frame less the local engine's time for that frame:
what Ray costs before its first frame, to be won back by parallelism.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from selection_latency import synthetic_episode  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="lite")
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--cpus", type=int, default=os.cpu_count() or 2, help="CPUs of the local Ray")
    args = parser.parse_args()
    import ray

    from omnieqa.engines import plan_memories
    from omnieqa.engines.local import LocalEngine
    from omnieqa.engines.ray_engine import RayEngine, connect
    from omnieqa.episode import load_episode
    from omnieqa.memory import ProjectionSettings
    from omnieqa.models import load_model

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        episode = load_episode(synthetic_episode(tmp / "episode", args.frames, args.width))
        one = replace(episode, frames=episode.frames[:1])
        settings = [ProjectionSettings("cube", args.width // 4)]
        model = load_model(args.model, device="cpu")
        runs = iter(range(100))

        def timed(engine, ep) -> tuple[float, int]:
            """Planning (Ray's: its model described by a task on the cluster, as the CLI does) and encoding."""
            t0 = time.perf_counter()
            planner = engine.describe_model() if isinstance(engine, RayEngine) else model
            report = engine.encode(plan_memories([ep], planner, tmp / f"cache{next(runs)}", settings))
            return time.perf_counter() - t0, report.frames

        local = LocalEngine(model)
        local_one, _ = timed(local, one)
        local_all, n = timed(local, episode)
        t0 = time.perf_counter()
        connect(num_cpus=args.cpus)  # a local Ray on 127.0.0.1, as `omnieqa ingest --engine ray` starts it
        init = time.perf_counter() - t0
        ray_one, _ = timed(RayEngine(args.model, "cpu", actors=1), one)
        print(f"{args.model}, {n} frames of {args.width}x{args.width // 2}, {args.cpus} CPUs")
        print(f"local engine       {n / local_all:6.2f} frames/s  ({local_all:.1f} s)")
        for actors in (1, 2):
            seconds, _ = timed(RayEngine(args.model, "cpu", actors=actors), episode)
            print(f"ray, {actors} actor{'s' if actors > 1 else ' '}      {n / seconds:6.2f} frames/s  ({seconds:.1f} s,"
                  f" {local_all / seconds:.2f}x local)")
        print(f"ray fixed overhead {init + ray_one - local_one:6.1f} s  (ray.init {init:.1f} s, a 1-frame run "
              f"{ray_one:.1f} s against {local_one:.1f} s locally)")
        ray.shutdown()


if __name__ == "__main__":
    main()
