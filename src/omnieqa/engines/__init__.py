"""Engines: where the work of ingest and evaluation runs, behind one interface.

- `encode(plans)`: encode the frames that the plans (`work.FramePlan`) list as missing into their memories' files;
- `run_groups(job, groups)`: run the worker that a `WorkerJob` builds (the evaluation's selection worker) over
  groups of work, results in group order. The caller hands the worker in, so the engines never import what
  drives them.

`local` (`LocalEngine`) runs them in this process, decoding in threads ahead of the model; `ray`
(`RayEngine`) runs them on a Ray cluster: Ray Data tasks decode and project, an actor pool holding the model
encodes, and actors holding the relevance models select for evaluation. Both write the same content-addressed
memory, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol, Sequence

from ..episode import Episode
from ..errors import OmniEQAError
from ..memory import Keep, ProjectionSettings, build_memory
from ..models.base import RelevanceModel
from .work import EncodeReport, FramePlan, default_batch_frames

ENGINES = ("local", "ray")


class EngineError(OmniEQAError):
    """An engine that cannot run: unknown name, Ray missing or unreachable."""


class GroupWorker(Protocol):
    def run(self, group: Any) -> Any:
        """The result of one group of work (for the evaluation: one episode's selections)."""


@dataclass(frozen=True)
class WorkerJob:
    """What `Engine.run_groups` runs: `make(config)` builds the worker (loading its models) once in each process or
    actor that runs groups. `make` is a module-level callable and `config` plain data (the evaluation's
    `SelectionJob`), so that a Ray engine can send both to its actors."""

    make: Callable[[Any], GroupWorker]
    config: Any

    def start(self) -> GroupWorker:
        return self.make(self.config)


class Engine(Protocol):
    local_device: bool  # whether a run's `device` is this machine's (else the engine checks it where it runs)

    def encode(self, plans: Sequence[FramePlan], show_progress: bool = False) -> EncodeReport:
        """Encode and store every frame the plans list as missing."""

    def run_groups(self, job: WorkerJob, groups: Iterable) -> Iterator:
        """`job.start().run(group)` for each group, yielded in the groups' order."""


def plan_memories(episodes: Sequence[Episode], model: RelevanceModel, cache_dir: str | Path | None,
                  settings: Sequence[ProjectionSettings], keep: Keep = "all") -> list[FramePlan]:
    """One plan per episode: its memory opened (manifest written, nothing encoded) and the frames it lacks."""
    return [FramePlan.of(build_memory(e, model, cache_dir, s, keep, show_progress=False, encode=False))
            for e, s in zip(episodes, settings)]


def check_engine(name: str) -> str:
    if name not in ENGINES:
        raise EngineError(f"--engine must be one of {', '.join(ENGINES)}, not {name!r}")
    return name


__all__ = ["ENGINES", "EncodeReport", "Engine", "EngineError", "FramePlan", "GroupWorker", "WorkerJob", "check_engine",
           "default_batch_frames", "plan_memories"]
