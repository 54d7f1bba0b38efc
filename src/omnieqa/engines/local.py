"""The local engine: one process, decode and projection in worker threads ahead of the model.

OpenCV's decoders and `cv2.remap` release the GIL, so `workers` threads decode and project the next `prefetch`
chunks while the model encodes the current one, and a writer thread stores the previous one; queues are bounded
(at most `prefetch` chunks decoded ahead, two waiting to be written), so memory stays flat however many frames
there are. On a GPU the projection runs there (torch `grid_sample`), leaving the CPU threads to decoding.
"""

from __future__ import annotations

import os
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import cv2

from ..models.base import RelevanceModel
from ..progress import progress_bar
from . import WorkerJob
from .work import (Chunk, EncodeReport, FramePlan, device_projection, encode_chunk, plan_chunks, prepare,
                   remove_orphans, write_chunk)


def default_workers() -> int:
    """Decode threads: the cores this process may use, at least 2."""
    return max(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 2)


@dataclass
class LocalEngine:
    """Encode frames into memories in this process; see the module docstring."""

    model: RelevanceModel | None = None  # needed by `encode` only
    batch_frames: int = 8
    workers: int = 0        # 0: default_workers()
    prefetch: int = 2       # chunks decoded ahead of the model
    projection: str = "auto"
    local_device = True

    def encode(self, plans: Sequence[FramePlan], show_progress: bool = False) -> EncodeReport:
        """Encode and store every frame the plans list as missing; returns what was done."""
        chunks = plan_chunks(plans, self.batch_frames)
        report = EncodeReport(frames=sum(len(c.frames) for c in chunks), chunks=len(chunks))
        on_device = device_projection(self.projection, getattr(self.model, "device", "cpu"))
        start = time.perf_counter()
        cv2_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)  # the workers are the parallelism; OpenCV's own pool on top would oversubscribe
        try:
            self._run(plans, chunks, on_device, report, show_progress)
        finally:
            cv2.setNumThreads(cv2_threads)
        remove_orphans(plans)
        report.seconds = time.perf_counter() - start
        return report

    def _run(self, plans: Sequence[FramePlan], chunks: list[Chunk], on_device: bool, report: EncodeReport,
             show_progress: bool) -> None:
        with ThreadPoolExecutor(self.workers or default_workers(), thread_name_prefix="decode") as pool, \
                ThreadPoolExecutor(1, thread_name_prefix="write") as writer:
            ahead: deque[tuple[Chunk, list[Future]]] = deque()
            writes: deque[Future] = deque()
            todo = iter(chunks)

            def submit_next() -> None:
                chunk = next(todo, None)
                if chunk is not None:
                    settings = plans[chunk.plan].settings
                    ahead.append((chunk, [pool.submit(prepare, f, settings, on_device) for f in chunk.frames]))

            for _ in range(max(1, self.prefetch)):
                submit_next()
            bar = progress_bar(range(len(chunks)), len(chunks), f"encoding {report.frames} frames",
                               enabled=show_progress and bool(chunks))
            for _ in bar:
                chunk, futures = ahead.popleft()
                submit_next()
                prepared = []
                for future in futures:
                    payload, seconds = future.result()
                    prepared.append(payload)
                    for stage, value in seconds.items():
                        report.stages[stage] += value
                plan = plans[chunk.plan]
                features = encode_chunk(self.model, prepared, plan.settings, on_device, plan.stored_keys,
                                        report.stages)
                writes.append(writer.submit(write_chunk, plan, chunk, features, report.stages))
                while len(writes) > 2:
                    writes.popleft().result()
            for future in writes:
                future.result()

    def run_groups(self, job: WorkerJob, groups: Iterable) -> Iterator:
        """`job.start().run(group)` for each group in turn, with one worker (models loaded once)."""
        worker = job.start()
        for group in groups:
            yield worker.run(group)
