"""Pipeline: episode -> memory -> scores -> selection -> the selected views at answer resolution.

One `Pipeline` serves many questions and episodes: the relevance model is loaded once, each episode's memory is
built (or opened) once and kept, and a question then costs only the question-dependent part.
"""

from __future__ import annotations

import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .checks import check_choice, check_device, check_folder
from .config import MethodConfig, PresetError, SelectorConfig, load_preset
from .episode import Episode
from .errors import OmniEQAError
from .memory import KEEPS, EpisodeMemory, ProjectionSettings, build_memory, default_cache_dir
from .models import Scores, load_model
from .selection import Selection, dags, mmr, top_k, uniform
from .views import CandidateView, auto_face_size, candidate_views, materialize, view_layout


class SelectionError(OmniEQAError, ValueError):
    """A question or K that cannot be served (empty question, K above the number of candidates)."""


def run_selector(config: SelectorConfig, views: Sequence[CandidateView], k: int,
                 relevance: np.ndarray | None = None, embeddings: np.ndarray | None = None) -> Selection:
    """Apply the configured selector to the candidates `views`, told each one's frame and whether it is
    horizontal unless `config.uniform` is "index"."""
    layout = view_layout(views) if config.uniform == "temporal" else (None, None)
    if config.name == "uniform":
        return uniform(len(views), k, *layout)
    if relevance is None:
        raise PresetError(f"selector {config.name} needs relevance scores: give the method a model")
    if config.name == "top_k":
        return top_k(relevance, k, *layout)
    if config.name == "dags":
        return dags(relevance, embeddings, k, config.gamma, config.tau, *layout)
    return mmr(relevance, embeddings, k, config.lam, *layout)


@dataclass
class SelectionResult:
    """What a method chose for one question, with everything needed to explain it."""

    question: str
    method: str
    k: int
    selection: Selection
    views: list[CandidateView]           # all candidates, in view order
    score: np.ndarray | None = None        # (N,) raw scores
    probability: np.ndarray | None = None  # (N,) match probabilities, if the model has them
    relevance: np.ndarray | None = None    # (N,) what the selector used
    relevance_on: str | None = None        # "probability" or "score": which of the two `relevance` is
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def selected(self) -> list[CandidateView]:
        return [self.views[i] for i in self.selection.indices]

    def _row(self, i: int) -> dict:
        view = self.views[i]
        return {"view": view.id, "frame": view.frame, "face": view.face,
                "score": None if self.score is None else float(self.score[i]),
                "probability": None if self.probability is None else float(self.probability[i])}

    def to_json(self, candidates: bool = False) -> dict:
        """The JSON object of `omnieqa select --json`; all candidates with `candidates`."""
        out = {"question": self.question, "method": self.method, "k": self.k, "fallback": self.selection.fallback,
               "selected": [self._row(i) for i in self.selection.indices]}
        if candidates:
            out["candidates"] = [self._row(i) for i in range(len(self.views))]
        out["seconds"] = {key: round(value, 6) for key, value in self.seconds.items()}
        return out


class MemoryPool:
    """Open memories shared by pipelines (methods of one relevance model use the same memory), the latest
    `size` kept: a real-size BLIP-2 memory holds ~2 GB of vision states, on the GPU once scored, so a run over
    many episodes must not accumulate them."""

    def __init__(self, size: int = 2):
        self.size = size
        self._open: OrderedDict[tuple, EpisodeMemory] = OrderedDict()

    def get(self, key: tuple, build) -> EpisodeMemory:
        if key not in self._open:
            self._open[key] = build()
            while len(self._open) > self.size:
                self._open.popitem(last=False)
        self._open.move_to_end(key)
        return self._open[key]


class Pipeline:
    """A method ready to answer selection queries; see the module docstring."""

    def __init__(self, config: MethodConfig | str, model=None, device: str | None = None,
                 cache_dir: str | Path | None = None, keep: str = "all", show_progress: bool = True,
                 require_memory: bool = False, memories: "MemoryPool | None" = None):
        self.config = load_preset(config) if isinstance(config, str) else config
        # checked here, before the model loads on first use
        check_choice(keep, KEEPS, "keep")
        check_device(device)
        if self.config.model is not None or model is not None:
            check_folder(cache_dir or default_cache_dir(), "the memory cache")
        self.device, self.cache_dir, self.keep, self.show_progress = device, cache_dir, keep, show_progress
        self.require_memory = require_memory
        self._model = model
        self.memories = memories or MemoryPool()
        if self.config.fine_tuned and self.config.model and "+" not in self.config.model \
                and self.config.model.startswith("blip2"):
            warnings.warn(f"method {self.config.name!r} uses the fine-tuned BLIP-2 in the paper, but {self.config.model}"
                          " has no adapter (blip2:<checkpoint>+<adapter folder>): running it pretrained", stacklevel=2)

    @property
    def model(self):
        """The relevance model, loaded on first use (None for methods without one)."""
        if self._model is None and self.config.model is not None:
            self._model = load_model(self.config.model, device=self.device)
        return self._model

    def face_size(self, episode: Episode) -> int:
        return self.config.face_size or auto_face_size(episode)

    def candidate_kind(self, episode: Episode) -> str:
        """The configured candidates; perspective episodes have no cube faces, so their frames are the candidates
        (as the paper runs its method on perspective observations)."""
        return self.config.candidates if episode.kind == "equirect" else "frames"

    def settings(self, episode: Episode) -> ProjectionSettings:
        return ProjectionSettings(self.candidate_kind(episode), self.config.face_size,
                                  self.config.interpolation).resolved(episode)

    def memory(self, episode: Episode) -> EpisodeMemory | None:
        """The episode's memory, built on first use and kept."""
        settings = self.settings(episode)  # checks the settings before the model loads
        if self.model is None:
            return None
        key = (id(self.model), settings, self.keep, str(self.cache_dir), str(episode.root.resolve()),
               tuple(f.path for f in episode.frames))
        return self.memories.get(key, lambda: build_memory(episode, self.model, self.cache_dir, settings,
                                                           keep=self.keep, show_progress=self.show_progress,
                                                           must_exist=self.require_memory))

    def candidates(self, episode: Episode) -> list[CandidateView]:
        return candidate_views(episode, self.candidate_kind(episode))

    def select(self, episode: Episode, question: str, k: int | None = None) -> SelectionResult:
        """Select views for one question."""
        return self.select_many(episode, [question], k)[0]

    def select_many(self, episode: Episode, questions: Sequence[str], k: int | Sequence[int] | None = None,
                    score_cache=None) -> list[SelectionResult]:
        """Select views for several questions about one episode, for one K or several (results ordered by
        question, then K). Relevance is scored once for all questions and K, batched over the questions; with a
        `score_cache` (`get(key, question) -> Scores | None`, `put(key, question, Scores)`) scores stored by an
        earlier run are reused, so variants of a method (other tau, gamma, lambda) cost no relevance at all."""
        ks = [k or self.config.k] if k is None or isinstance(k, int) else list(k)
        cleaned = [q.strip() for q in questions]
        if any(not q for q in cleaned):
            raise SelectionError("the question is empty; ask something about the episode")
        start = time.perf_counter()
        memory = self.memory(episode)
        views = memory.views if memory else self.candidates(episode)
        if max(ks) > len(views):
            raise SelectionError(f"k={max(ks)} but episode {episode.name} has only {len(views)} candidate views; "
                                 f"use -k {len(views)} or less")
        opened = time.perf_counter()
        scores = self._scores(memory, cleaned, score_cache) if memory else None
        embeddings = memory.embeddings() if memory else None
        per_question_scoring = (time.perf_counter() - opened) / len(cleaned)
        threshold_on = self.config.selector.threshold_on
        relevance_on = None if scores is None else \
            ("probability" if threshold_on == "probability" and scores.probability is not None else "score")
        results = []
        for q, question in enumerate(cleaned):
            relevance = scores[q].relevance(threshold_on)[0] if scores else None
            for kk in ks:
                t0 = time.perf_counter()
                selection = run_selector(self.config.selector, views, kk, relevance, embeddings)
                seconds = {"ingest": (opened - start) if q == 0 and kk == ks[0] else 0.0,
                           "scoring": per_question_scoring if kk == ks[0] else 0.0,
                           "selection": time.perf_counter() - t0}
                results.append(SelectionResult(
                    question, self.config.name, kk, selection, views,
                    score=None if scores is None else scores.score[q],
                    probability=None if scores is None or scores.probability is None else scores.probability[q],
                    relevance=relevance, relevance_on=relevance_on, seconds=seconds))
        return results

    def _scores(self, memory: EpisodeMemory, questions: list[str], cache) -> Scores:
        if cache is None:
            return memory.score(questions)
        cached = [cache.get(memory.score_key, q) for q in questions]
        todo = [q for q, c in zip(questions, cached) if c is None]
        fresh = iter(memory.score(todo).split()) if todo else iter(())
        rows = []
        for question, hit in zip(questions, cached):
            if hit is None:
                hit = next(fresh)
                cache.put(memory.score_key, question, hit)
            rows.append(hit)
        return Scores.stack(rows)

    def materialize(self, episode: Episode, result: SelectionResult) -> list[np.ndarray]:
        """The selected views' pixels, in selection order, at answer resolution (faces of the configured size and
        interpolation, or whole frames)."""
        start = time.perf_counter()
        pixels = materialize(episode, result.selected, self.face_size(episode), self.config.interpolation)
        result.seconds["materialization"] = time.perf_counter() - start
        return pixels
