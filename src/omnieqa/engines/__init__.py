"""Engines: where the work of ingest and evaluation runs, behind one interface.

- `encode(plans)`: encode the frames that the plans (`work.FramePlan`) list as missing into their memories' files;
- `run_groups(worker_args, groups)`: run `evaluation.runs.EpisodeWorker` over episode groups, results in group order.

`local` (`LocalEngine`) runs them in this process, decoding in threads ahead of the model; `ray`
(`RayEngine`) runs them on a Ray cluster: Ray Data tasks decode and project, an actor pool holding the model
encodes, and actors holding the relevance models select for evaluation. Both write the same content-addressed
memory, bit for bit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Iterator, Protocol, Sequence

from ..episode import Episode
from ..errors import OmniEQAError
from ..memory import Keep, ProjectionSettings, build_memory
from ..models.base import RelevanceModel
from .work import EncodeReport, FramePlan, default_batch_frames

ENGINES = ("local", "ray")


class EngineError(OmniEQAError):
    """An engine that cannot run: unknown name, Ray missing or unreachable."""


class Engine(Protocol):
    local_device: bool  # whether a run's `device` is this machine's (else the engine checks it where it runs)

    def encode(self, plans: Sequence[FramePlan], show_progress: bool = False) -> EncodeReport:
        """Encode and store every frame the plans list as missing."""

    def run_groups(self, worker_args: tuple, groups: Iterable) -> Iterator:
        """`EpisodeWorker(*worker_args).run(group)` for each group, yielded in the groups' order."""


def plan_memories(episodes: Sequence[Episode], model: RelevanceModel, cache_dir: str | Path | None,
                  settings: Sequence[ProjectionSettings], keep: Keep = "all") -> list[FramePlan]:
    """One plan per episode: its memory opened (manifest written, nothing encoded) and the frames it lacks."""
    return [FramePlan.of(build_memory(e, model, cache_dir, s, keep, show_progress=False, encode=False))
            for e, s in zip(episodes, settings)]


def check_engine(name: str) -> str:
    if name not in ENGINES:
        raise EngineError(f"--engine must be one of {', '.join(ENGINES)}, not {name!r}")
    return name


__all__ = ["ENGINES", "EncodeReport", "Engine", "EngineError", "FramePlan", "check_engine", "default_batch_frames",
           "plan_memories"]
