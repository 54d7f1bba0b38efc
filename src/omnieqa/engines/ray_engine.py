"""The Ray engine: ingest and evaluation across the cores and GPUs of a Ray cluster.

Ingest is a Ray Data pipeline over the chunks of `work.plan_chunks`: read tasks decode (and on CPU actors project)
each chunk, and an actor pool, each actor holding the model once (`num_gpus=1` per actor on GPU nodes, a fraction
of a CPU otherwise), encodes it and writes its frames straight into the content-addressed memory; its atomic
per-frame files make concurrent and repeated writers safe. A memory's key depends on the device that encodes
(the model's description names it), so the driver plans with `RayEngine.describe_model()`, the model as one task
on the cluster loads it on the actors' device; each actor checks that its own key is the plan's.

Evaluation sends each episode group to one of a pool of actors holding the relevance models; the driver gets the
selections (and the selected views' pixels) back in order, answers and appends. Actors that die are restarted
and their work rerun (Ray Data's actor pools restart without bound, the evaluation actors `RESTARTS` times);
since a rerun writes the same bytes to the same files and the driver alone writes predictions, nothing is lost
or duplicated. The project's own errors raised in a task or
actor (a corrupt frame, a missing checkpoint) reach the caller as themselves, without Ray's wrapping.
"""

from __future__ import annotations

import copy
import time
from collections import defaultdict, deque
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

from ..errors import OmniEQAError, ParameterError
from ..progress import progress_bar
from . import EngineError, WorkerJob
from .ray_cluster import connect, quiet_ray_data, resources_text, user_error
from .work import (Chunk, EncodeReport, FramePlan, device_projection, encode_chunk, plan_chunks, prepare,
                   remove_orphans, write_chunk)

RESTARTS = 3  # an actor that keeps dying (out of memory, a bad GPU) fails the run after this many restarts


@contextmanager
def _user_errors():
    try:
        yield
    except Exception as exc:
        cause = user_error(exc)
        if cause is None:
            raise
        raise cause from None


@dataclass(frozen=True)
class ModelCard:
    """A model loaded on the cluster, as the driver plans with it: its spec, description and feature names (what
    `memory.build_memory(..., encode=False)` reads of a `RelevanceModel`), no weights. It cannot encode."""

    spec: str
    description: dict
    feature_keys: tuple[str, ...]
    state_keys: tuple[str, ...]
    embedding_key: str
    has_probability: bool

    @classmethod
    def of(cls, model) -> "ModelCard":
        return cls(model.spec, model.describe(), tuple(model.feature_keys), tuple(model.state_keys),
                   model.embedding_key, model.has_probability)

    def describe(self) -> dict:
        return copy.deepcopy(self.description)


def _card(spec: str, device: str) -> ModelCard:
    """A task: the model loaded as an encoder actor loads it, described."""
    from ..models import load_model

    return ModelCard.of(load_model(spec, device=device))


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


def check_plans(model, plans: Sequence[FramePlan]) -> None:
    """Refuse to write features of `model` into memories planned for another (other weights, dtype or device:
    their keys differ), rather than store them under a wrong key."""
    from ..memory import settings_key

    for plan in {p.key: p for p in plans}.values():
        key = settings_key(model, plan.settings, plan.keep)
        if key != plan.key:
            described = model.describe()
            raise EngineError(f"the actor's {model.spec} ({described.get('dtype')} on {described.get('device')}) "
                              f"has memory key {key}, the plan's is {plan.key}: the plan was made for another "
                              "checkpoint, dtype or device; every node must load the same checkpoint")


def _starting(build, check=lambda _: None) -> tuple[object, OmniEQAError | None]:
    """What an actor builds as it starts, or the project's error that stopped it, for its first call to raise:
    Ray hands a task's exception to the caller, but keeps an actor's creation error only as text."""
    try:
        built = build()
        check(built)
        return built, None
    except OmniEQAError as exc:
        return None, exc


class _Encode:
    """An actor of the pool: the model, loaded once; encodes chunks and writes their frame files."""

    def __init__(self, spec: str, device: str | None, threads: int | None, jobs: list, on_device: bool):
        import ray
        import torch

        from ..models import load_model

        if threads:
            torch.set_num_threads(threads)  # a model's bits can depend on its thread count
        self.jobs, self.on_device = ray.get(jobs[0]), on_device  # a reference the driver holds: see encode
        self.model, self.error = _starting(lambda: load_model(spec, device=device),
                                           lambda model: check_plans(model, [j.plan for j in self.jobs]))

    def __call__(self, batch: dict) -> dict:
        if self.error is not None:
            raise self.error
        stages: dict[str, float] = defaultdict(float)
        for i, pixels in zip(batch["chunk"], batch["pixels"]):
            job = self.jobs[int(i)]
            prepared = list(pixels) if self.on_device or job.plan.settings.candidates == "frames" else \
                [list(frame) for frame in pixels]
            features = encode_chunk(self.model, prepared, job.plan.settings, self.on_device,
                                    job.plan.stored_keys, stages)
            write_chunk(job.plan, job.chunk, features, stages)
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

    local_device = False  # `device` names the actors' device, which the cluster has (see resolve_device)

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

    def resolve_device(self) -> str:
        """The actors' device, checked against the cluster rather than this machine (a driver on a head node
        needs no GPU): cuda asks one GPU per actor, so the cluster must have GPUs; None is cuda when it has
        some, else cpu. Sets and returns `device`."""
        import torch

        try:
            parsed = torch.device(self.device or "cpu")
        except (RuntimeError, TypeError):
            raise ParameterError(f"device {self.device!r}: not a device; use cpu or cuda") from None
        if parsed.type not in ("cpu", "cuda") or parsed.index not in (None, 0):
            raise ParameterError(f"device {self.device!r}: with --engine ray use cpu, or cuda (Ray gives each "
                                 "actor one GPU of its node)")
        connect(self.address, self.num_cpus)
        import ray

        has_gpus = ray.cluster_resources().get("GPU", 0) >= 1
        if parsed.type == "cuda" and not has_gpus:
            raise EngineError(f"device {self.device!r}: the Ray cluster has no GPU (its resources: "
                              f"{resources_text(ray.cluster_resources())}); use --device cpu or add GPU nodes")
        self.device = parsed.type if self.device is not None else "cuda" if has_gpus else "cpu"
        return self.device

    def describe_model(self) -> ModelCard:
        """The model as the actors load it (on their device, on the cluster), for the driver to plan memories
        with: one task with an actor's resources loads it and describes it, so the memory keys are those of
        the device that encodes, and the driver loads no model."""
        if not self.model_spec:
            raise EngineError("the Ray engine needs a model spec to encode")
        device = self.resolve_device()
        import ray

        options = self._actor_options()
        # a GPU task's worker exits after it (max_calls=1), so that its CUDA memory is free for the actors
        task = ray.remote(num_cpus=options["num_cpus"], num_gpus=options["num_gpus"],
                          max_calls=1 if self.gpus else 0)(_card)
        with _user_errors():
            return ray.get(task.remote(self.model_spec, device))

    def encode(self, plans: Sequence[FramePlan], show_progress: bool = False) -> EncodeReport:
        """Encode and store every frame the plans list as missing, on the cluster. An actor refuses plans made
        for another device or checkpoint (`check_plans`): plan with `describe_model()`."""
        if not self.model_spec:
            raise EngineError("the Ray engine needs a model spec to encode")
        chunks = plan_chunks(plans, self.batch_frames)
        report = EncodeReport(frames=sum(len(c.frames) for c in chunks), chunks=len(chunks))
        if not chunks:
            return report
        start = time.perf_counter()
        device = self.resolve_device()
        import ray
        import ray.data

        quiet_ray_data()
        on_device = device_projection(self.projection, device)
        jobs = [_ChunkJob(c, plans[c.plan]) for c in chunks]
        # The actors get the jobs through a reference this call holds until the run ends, so that an actor
        # restarted late still finds them (Ray keeps by-value constructor arguments only while it needs them).
        jobs_ref = ray.put(jobs)
        options = self._actor_options()
        ds = ray.data.from_items([{"chunk": i} for i in range(len(jobs))], override_num_blocks=len(jobs))
        ds = ds.map(_read_task(jobs, on_device), num_cpus=self.read_cpus)
        ds = ds.map_batches(_Encode, batch_size=1, compute=ray.data.ActorPoolStrategy(size=self.actors),
                            fn_constructor_args=(self.model_spec, device, self._threads(), [jobs_ref], on_device),
                            num_cpus=options["num_cpus"], num_gpus=options["num_gpus"])
        done = set()
        with _user_errors():
            for row in progress_bar(ds.iter_rows(), len(jobs), f"encoding {report.frames} frames on Ray",
                                    enabled=show_progress):
                done.add(int(row["chunk"]))
                for stage in ("decode", "project", "encode", "write"):
                    report.stages[stage] += float(row[stage])
                report.stages["project"] += float(row["device_project"])
        del jobs_ref
        missing = set(range(len(jobs))) - done
        if missing:
            raise RuntimeError(f"Ray returned no result for chunks {sorted(missing)[:5]}")
        remove_orphans(plans)
        report.seconds = time.perf_counter() - start
        return report

    def run_groups(self, job: WorkerJob, groups: Iterable) -> Iterator:
        """`job.start().run(group)` on a pool of `actors` actors, at most two groups in flight per actor, yielded
        in the groups' order."""
        groups = list(groups)
        if not groups:  # a finished run starts no actors (they would load the models for nothing)
            return
        self.resolve_device()
        import ray

        options = self._actor_options()
        threads = self._threads()
        worker = ray.remote(_ThreadedWorker).options(**options)
        actors = [worker.remote(threads, job) for _ in range(self.actors)]
        in_flight: deque = deque()
        try:
            with _user_errors():
                for i, group in enumerate(groups):
                    in_flight.append(actors[i % len(actors)].run.remote(group))
                    if len(in_flight) >= 2 * len(actors):
                        yield ray.get(in_flight.popleft())
                while in_flight:
                    yield ray.get(in_flight.popleft())
        finally:  # work still queued (after an error) is cancelled first: a killed actor's tasks would be retried
            for ref in in_flight:
                ray.cancel(ref)
            for actor in actors:
                ray.kill(actor)


class _ThreadedWorker:
    """The worker a `WorkerJob` builds, in an actor, with the torch thread count the driver asks for."""

    def __init__(self, threads: int | None, job: WorkerJob):
        import torch

        if threads:
            torch.set_num_threads(threads)
        self.worker, self.error = _starting(job.start)

    def run(self, group):
        if self.error is not None:
            raise self.error
        return self.worker.run(group)
