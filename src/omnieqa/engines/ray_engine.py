"""The Ray engine: ingest and evaluation across the cores and GPUs of a Ray cluster.

Ingest is a Ray Data pipeline over the chunks of `work.plan_chunks`: read tasks decode (and on CPU actors project)
each chunk, and an actor pool, each actor holding the model once (`num_gpus=1` per actor on GPU nodes, a fraction
of a CPU otherwise), encodes it and writes its frames straight into the content-addressed memory; its atomic
per-frame files make concurrent and repeated writers safe. Evaluation sends each episode group to one of a pool of
actors holding the relevance models; the driver gets the selections (and the selected views' pixels) back in
order, answers and appends. Actors that die are restarted and their work rerun (Ray Data's actor pools restart
without bound, the evaluation actors `RESTARTS` times); since a rerun writes the same bytes to the same files and
the driver alone writes predictions, nothing is lost or duplicated.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections import defaultdict, deque
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

from . import EngineError
from .work import Chunk, EncodeReport, FramePlan, device_projection, encode_chunk, plan_chunks, prepare

RESTARTS = 3  # an actor that keeps dying (out of memory, a bad GPU) fails the run after this many restarts


def _check_reachable(address: str, timeout: float = 3.0) -> None:
    """Fail fast on a host:port nobody listens on (ray.init would retry for a long time)."""
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise EngineError(f"--ray-address {address!r}: expected host:port, ray://host:port or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise EngineError(f"--ray-address {address}: no Ray cluster answers there ({exc.strerror or exc}); "
                          "start one with `ray start --head` or leave the option out for a local Ray") from None


def loopback_only() -> None:
    """Make a local Ray advertise and bind 127.0.0.1 only. Ray resolves `_node_ip_address="127.0.0.1"` to the
    machine's outward address unless it believes clusters are off (its switch for laptops), so that switch is set:
    for this process (also when Ray is imported already) and, through the environment, for every process it
    starts."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    constants = sys.modules.get("ray._private.ray_constants")
    if constants is not None:
        constants.ENABLE_RAY_CLUSTER = False


def connect(address: str | None = None, num_cpus: int | None = None) -> None:
    """Join the Ray cluster at `address`, or start a local one bound to 127.0.0.1 (no dashboard, no usage stats).
    Nothing happens when this process is connected already."""
    if address not in (None, "auto"):
        _check_reachable(address)
    if address is None:
        loopback_only()
    try:
        import ray
    except ImportError:
        raise EngineError("--engine ray needs Ray: pip install 'omnieqa[ray]'") from None
    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None:
        ray.init(num_cpus=num_cpus, _node_ip_address="127.0.0.1", include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
        return
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError) as exc:
        raise EngineError(f"--ray-address {address}: {str(exc).splitlines()[0]}") from None


@dataclass(frozen=True)
class _ChunkJob:
    """What a read task and an encoder actor need of a chunk (plain data, sent to the cluster)."""

    chunk: Chunk
    plan: FramePlan


def _read_task(jobs: Sequence[_ChunkJob], on_device: bool):
    """The read task of a chunk row: its frames decoded (and projected unless the actors project on their GPU)."""
    def read(row: dict) -> dict:
        import numpy as np

        job = jobs[row["chunk"]]
        prepared, seconds = zip(*(prepare(f, job.plan.settings, on_device) for f in job.chunk.frames))
        whole = on_device or job.plan.settings.candidates == "frames"
        pixels = np.stack(prepared if whole else [np.stack(views) for views in prepared])
        return {"chunk": row["chunk"], "pixels": pixels, "decode": sum(s.get("decode", 0.0) for s in seconds),
                "project": sum(s.get("project", 0.0) for s in seconds)}

    return read


class _Encode:
    """An actor of the pool: the model, loaded once; encodes chunks and writes their frame files."""

    def __init__(self, spec: str, device: str | None, threads: int | None, jobs: Sequence[_ChunkJob],
                 on_device: bool):
        import torch

        from ..memory import settings_key
        from ..models import load_model

        if threads:
            torch.set_num_threads(threads)  # a model's bits can depend on its thread count
        self.model = load_model(spec, device=device)
        self.jobs, self.on_device = jobs, on_device
        for job in {j.plan.key: j for j in jobs}.values():
            key = settings_key(self.model, job.plan.settings, job.plan.keep)
            if key != job.plan.key:
                raise EngineError(f"the actor's {spec} has memory key {key}, the driver's {job.plan.key}: load the "
                                  "same checkpoint on every node")

    def __call__(self, batch: dict) -> dict:
        stages: dict[str, float] = defaultdict(float)
        for i, pixels in zip(batch["chunk"], batch["pixels"]):
            job = self.jobs[int(i)]
            prepared = list(pixels) if self.on_device or job.plan.settings.candidates == "frames" else \
                [list(frame) for frame in pixels]
            features = encode_chunk(self.model, prepared, job.plan.settings, self.on_device,
                                    job.plan.stored_keys, stages)
            t0 = time.perf_counter()
            for frame_hash, part in zip(job.chunk.hashes, features):
                job.plan.write(frame_hash, part)
            stages["write"] += time.perf_counter() - t0
        return {"chunk": batch["chunk"], "decode": batch["decode"], "project": batch["project"],
                "device_project": [stages["project"]], "encode": [stages["encode"]], "write": [stages["write"]]}


@dataclass
class RayEngine:
    """Run ingest and evaluation on Ray; see the module docstring. `actor_cpus` defaults to 1 per actor on GPU
    nodes and to a fraction on CPUs, so that the read tasks keep cores to run on; `threads`: torch threads per
    actor (default: this process's, so CPU memories equal the local engine's)."""

    model_spec: str | None = None
    device: str | None = None
    batch_frames: int = 8
    actors: int = 1
    address: str | None = None
    actor_cpus: float | None = None
    threads: int | None = None
    projection: str = "auto"
    num_cpus: int | None = None  # of a local Ray started here
    read_cpus: float = 0.25

    @property
    def gpus(self) -> float:
        return 1.0 if self.device is not None and str(self.device).startswith("cuda") else 0.0

    def _actor_options(self) -> dict:
        cpus = self.actor_cpus if self.actor_cpus is not None else (1.0 if self.gpus else 0.5)
        return {"num_cpus": cpus, "num_gpus": self.gpus, "max_restarts": RESTARTS, "max_task_retries": RESTARTS}

    def _threads(self) -> int | None:
        if self.threads or self.gpus:
            return self.threads
        import torch

        return torch.get_num_threads()

    def encode(self, plans: Sequence[FramePlan], show_progress: bool = False) -> EncodeReport:
        """Encode and store every frame the plans list as missing, on the cluster."""
        if not self.model_spec:
            raise EngineError("the Ray engine needs a model spec to encode")
        chunks = plan_chunks(plans, self.batch_frames)
        report = EncodeReport(frames=sum(len(c.frames) for c in chunks), chunks=len(chunks))
        if not chunks:
            return report
        start = time.perf_counter()
        connect(self.address, self.num_cpus)
        import ray
        import ray.data

        ray.data.DataContext.get_current().enable_progress_bars = show_progress
        on_device = device_projection(self.projection, self.device or "cpu")
        jobs = [_ChunkJob(c, plans[c.plan]) for c in chunks]
        options = self._actor_options()
        ds = ray.data.from_items([{"chunk": i} for i in range(len(jobs))], override_num_blocks=len(jobs))
        ds = ds.map(_read_task(jobs, on_device), num_cpus=self.read_cpus)
        ds = ds.map_batches(_Encode, batch_size=1, compute=ray.data.ActorPoolStrategy(size=self.actors),
                            fn_constructor_args=(self.model_spec, self.device, self._threads(), jobs, on_device),
                            num_cpus=options["num_cpus"], num_gpus=options["num_gpus"])
        done = set()
        for row in ds.iter_rows():
            done.add(int(row["chunk"]))
            for stage in ("decode", "project", "encode", "write"):
                report.stages[stage] += float(row[stage])
            report.stages["project"] += float(row["device_project"])
        missing = set(range(len(jobs))) - done
        if missing:
            raise RuntimeError(f"Ray returned no result for chunks {sorted(missing)[:5]}")
        report.seconds = time.perf_counter() - start
        return report

    def run_groups(self, worker_args: tuple, groups: Iterable) -> Iterator:
        """`EpisodeWorker(*worker_args).run(group)` on a pool of `actors` actors, at most two groups in flight per
        actor, yielded in the groups' order."""
        groups = list(groups)
        if not groups:  # a finished run starts no actors (they would load the models for nothing)
            return
        connect(self.address, self.num_cpus)
        import ray

        options = self._actor_options()
        threads = self._threads()
        worker = ray.remote(_ThreadedWorker).options(**options)
        actors = [worker.remote(threads, *worker_args) for _ in range(self.actors)]
        in_flight: deque = deque()
        try:
            for i, group in enumerate(groups):
                in_flight.append(actors[i % len(actors)].run.remote(group))
                if len(in_flight) >= 2 * len(actors):
                    yield ray.get(in_flight.popleft())
            while in_flight:
                yield ray.get(in_flight.popleft())
        finally:
            for actor in actors:
                ray.kill(actor)


class _ThreadedWorker:
    """`EpisodeWorker` in an actor, with the torch thread count the driver asks for."""

    def __init__(self, threads: int | None, *worker_args):
        import torch

        from ..evaluation.runs import EpisodeWorker

        if threads:
            torch.set_num_threads(threads)
        self.worker = EpisodeWorker(*worker_args)

    def run(self, group):
        return self.worker.run(group)
