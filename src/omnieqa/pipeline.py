"""Pipeline: episode -> memory -> scores -> selection -> the selected views at answer resolution.

One `Pipeline` serves many questions and episodes: the relevance model is loaded once, each episode's memory is
built (or opened) once and kept, and a question then costs only the question-dependent part.
"""

from __future__ import annotations

import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path
from typing import Sequence

import numpy as np

from .checks import check_choice, check_device, check_folder
from .config import MethodConfig, load_method
from .episode import Episode
from .errors import OmniEQAError, counted
from .memory import KEEPS, EpisodeMemory, ProjectionSettings, build_memory
from .models import Blip2Spec, LiteSpec, Scores, load_model, parse_spec
from .store import default_cache_dir
from .models.base import description_key
from .residency import MemoryBudget
from .selection import Selection, earlier_similarity
from .selectors import run_selector
from .views import CandidateView, auto_face_size, candidate_views, materialize


#: lite scores a view by the ImageNet labels it shows, which says little about where in the view they are
#: (benchmarks/real_seams.py: on panoramas turned so that objects lie on seams it frames them whole for 0.29-0.47
#: of the questions where it sees them for 0.57-0.80)
LITE_REFINE_WARNING = ("refinement follows lite's probability, which does not locate objects within a view: it "
                       "keeps each chosen view's centre in sight (keep_deg), but may turn the rest of the evidence "
                       "out of view (benchmarks/real_seams.py)")


class SelectionError(OmniEQAError, ValueError):
    """A question or K that cannot be served (empty question, K above the number of candidates)."""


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
    refined: RefinedViews | None = None    # the selected views after refinement, when the method refines
    config: dict | None = None             # how it was made: `Pipeline.resolved_config`
    similarity: tuple[np.ndarray, np.ndarray] | None = None  # `selection.earlier_similarity` of the choice

    @property
    def chosen(self) -> list[CandidateView]:
        """The selector's choice, in selection order (before any refinement)."""
        return [self.views[i] for i in self.selection.indices]

    @property
    def selected(self) -> list[CandidateView]:
        """The views the answerer gets, in selection order: refined when the method refines."""
        return list(self.refined.views) if self.refined else self.chosen

    def _row(self, i: int) -> dict:
        return _view_row(self.views[i], None if self.score is None else self.score[i],
                         None if self.probability is None else self.probability[i])

    def _selected_rows(self) -> list[dict]:
        if self.refined is None:
            return [self._row(i) for i in self.selection.indices]
        r = self.refined
        return [{**_view_row(v, None if r.score is None else r.score[j],
                             None if r.probability is None else r.probability[j]), "refined_from": c.id}
                for j, (v, c) in enumerate(zip(r.views, r.origins))]

    def explanation(self) -> dict | None:
        """Why each chosen candidate (before any refinement) was chosen, from the selector's own record: its
        relevance, whether it passed gamma (DAGS only, else None), its largest cosine to the candidates chosen
        before it and which of them that was, and how many candidates tau turned away as too like it; and every
        candidate tau turned away. None without relevance (a method with no model) or without `config`."""
        if self.relevance is None or self.config is None:
            return None
        selector = self.config["method"]["selector"]
        gamma = selector["gamma"] if selector["name"] == "dags" else None
        chosen = list(self.selection.indices)
        blocked = [c for _, c in self.selection.rejected]
        rows = []
        for j, i in enumerate(chosen):
            first = self.similarity is None or j == 0
            rows.append({"view": self.views[i].id, "relevance": float(self.relevance[i]),
                         "passed_gamma": None if gamma is None else bool(self.relevance[i] >= gamma),
                         "max_cosine_to_earlier": None if first else float(self.similarity[0][j]),
                         "most_similar_earlier": None if first else self.views[chosen[self.similarity[1][j]]].id,
                         "rejected_by_tau": blocked.count(i)})
        return {"relevance_on": self.relevance_on, "gamma": gamma,
                "tau": selector["tau"] if selector["name"] == "dags" else None, "chosen": rows,
                "rejected_by_tau": [{"view": self.views[r].id, "like": self.views[c].id}
                                    for r, c in self.selection.rejected]}

    def to_json(self, candidates: bool = False) -> dict:
        """The JSON object of `omnieqa select --json`; all candidates with `candidates`. Every view carries where
        it looks (yaw_deg, pitch_deg, fov_deg; None for whole frames); refined views name the view they were
        refined from; `config` says how it was made (`Pipeline.resolved_config`), `explanation` why each view
        was chosen (`explanation`)."""
        out = {"question": self.question, "method": self.method, "k": self.k, "fallback": self.selection.fallback,
               "selected": self._selected_rows()}
        if self.config is not None:
            out["config"] = self.config
            out["explanation"] = self.explanation()
        if self.refined is not None:
            out["refinement"] = {"moves": self.refined.moves, "probed": self.refined.probed}
        if candidates:
            out["candidates"] = [self._row(i) for i in range(len(self.views))]
        out["seconds"] = {key: round(value, 6) for key, value in self.seconds.items()}
        return out


@dataclass(frozen=True)
class RefinedViews:
    """Refined views in selection order with their raw scores and probabilities (K,), as `SelectionResult`'s are
    for candidates; `moves`, `probed` and `origins` (the view each was refined from) as in `refine.Refinement`."""

    views: tuple[CandidateView, ...]
    score: np.ndarray | None
    probability: np.ndarray | None
    moves: int
    probed: int
    origins: tuple[CandidateView, ...]


def _view_row(view: CandidateView, score, probability) -> dict:
    yaw, pitch, fov = (None, None, None) if view.spec is None else view.spec.angles
    return {"view": view.id, "frame": view.frame, "face": view.face, "yaw_deg": yaw, "pitch_deg": pitch,
            # a view outside a shortlist has no ITM score (-inf in the arrays): JSON has no infinity
            "fov_deg": fov, "score": None if score is None or not np.isfinite(score) else float(score),
            "probability": None if probability is None else float(probability)}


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
                 require_memory: bool = False, memories: "MemoryPool | None" = None,
                 budget: MemoryBudget = MemoryBudget()):
        self.config = load_method(config) if isinstance(config, str) else config
        # checked here, before the model loads on first use
        check_choice(keep, KEEPS, "keep")
        check_device(device)
        if self.config.model is not None or model is not None:
            check_folder(cache_dir or default_cache_dir(), "the memory cache")
        self.device, self.cache_dir, self.keep, self.show_progress = device, cache_dir, keep, show_progress
        self.budget = budget  # where the memories' states are kept (`omnieqa.residency`)
        self.require_memory = require_memory
        self._model = model
        self.memories = memories or MemoryPool()
        spec = parse_spec(self.config.model) if self.config.model is not None else None
        if self.config.fine_tuned and isinstance(spec, Blip2Spec) and spec.adapter is None:
            warnings.warn(f"method {self.config.name!r} uses the fine-tuned BLIP-2 in the paper, but {self.config.model}"
                          " has no adapter (blip2:<checkpoint>+local:<adapter folder>): running it pretrained",
                          stacklevel=2)
        if self.config.refine is not None and isinstance(spec, LiteSpec):
            warnings.warn(LITE_REFINE_WARNING, stacklevel=2)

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

    def memory(self, episode: Episode, base: EpisodeMemory | None = None) -> EpisodeMemory | None:
        """The episode's memory, built on first use and kept; `base`: an open memory of the episode's first
        frames, which is extended (`build_memory`'s `base`)."""
        settings = self.settings(episode)  # checks the settings before the model loads
        if self.model is None:
            return None
        key = (id(self.model), settings, self.keep, self.budget, str(self.cache_dir), str(episode.root.resolve()),
               tuple(f.path for f in episode.frames))
        return self.memories.get(key, lambda: build_memory(episode, self.model, self.cache_dir, settings,
                                                           keep=self.keep, show_progress=self.show_progress,
                                                           must_exist=self.require_memory, base=base,
                                                           budget=self.budget))

    def candidates(self, episode: Episode) -> list[CandidateView]:
        return candidate_views(episode, self.candidate_kind(episode))

    def resolved_config(self, episode: Episode, memory: EpisodeMemory | None = None) -> dict:
        """How this pipeline selects on `episode`, every default resolved, JSON-able: "method", the config
        (`MethodConfig.model_dump`) with the candidates and face size the episode gets (whole frames, and no face
        size, for a perspective episode; a quarter of the frame width unless set); "model", the relevance model
        as the memory keys it (its spec, its one description, that description's key, the memory's key), None
        without one; "keep", what the memory keeps (None without a memory)."""
        settings = self.settings(episode)
        method = self.config.model_copy(update={"candidates": settings.candidates, "face_size": settings.face_size})
        model = None
        if memory is not None:
            description = memory.model.describe()
            model = {"spec": memory.model.spec, "description": description,
                     "description_key": description_key(description), "memory_key": memory.key}
        return {"method": method.model_dump(mode="json"), "model": model,
                "keep": self.keep if memory is not None else None}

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
            raise SelectionError(f"k={max(ks)} but episode {episode.name} has only "
                                 f"{counted(len(views), 'candidate view')}; use -k {len(views)} or less")
        opened = time.perf_counter()
        scores = self._scores(memory, cleaned, score_cache) if memory else None
        embeddings = memory.embeddings() if memory else None
        redundancy = memory.model.redundancy if memory else None
        per_question_scoring = (time.perf_counter() - opened) / len(cleaned)
        threshold_on = self.config.selector.threshold_on
        relevance_on = None if scores is None else \
            ("probability" if threshold_on == "probability" and scores.probability is not None else "score")
        index = {v: i for i, v in enumerate(views)} if self.config.refine is not None and memory else None
        config = self.resolved_config(episode, memory)
        results = []
        for q, question in enumerate(cleaned):
            relevance = scores[q].relevance(threshold_on)[0] if scores else None
            for kk in ks:
                t0 = time.perf_counter()
                selection = run_selector(self.config.selector, views, kk, relevance, embeddings, redundancy)
                seconds = {"ingest": (opened - start) if q == 0 and kk == ks[0] else 0.0,
                           "scoring": per_question_scoring if kk == ks[0] else 0.0,
                           "selection": time.perf_counter() - t0}
                result = SelectionResult(
                    question, self.config.name, kk, selection, views,
                    score=None if scores is None else scores.score[q],
                    probability=None if scores is None or scores.probability is None else scores.probability[q],
                    relevance=relevance, relevance_on=relevance_on, seconds=seconds,
                    config={**config, "method": {**config["method"], "k": kk}},
                    similarity=None if embeddings is None else earlier_similarity(embeddings, selection.indices))
                if self.config.refine is not None and memory is not None:
                    t1 = time.perf_counter()
                    result.refined = self._refine(memory, result, embeddings, index)
                    seconds["refinement"] = time.perf_counter() - t1
                results.append(result)
        return results

    def _refine(self, memory: EpisodeMemory, result: SelectionResult, embeddings: np.ndarray,
                index: dict[CandidateView, int]) -> RefinedViews:
        """`omnieqa.refine` of the result's chosen views; probes that are candidates (`index`: candidate -> its
        position) reuse their scores, the others the memory's kept rows (`EpisodeMemory.probes`)."""
        from .refine import Reserve, refine_views  # only a method that refines needs it

        on = self.config.selector.threshold_on
        probed: dict[CandidateView, tuple] = {}  # view -> (raw score, probability or None, relevance, embedding)

        def known(view: CandidateView) -> tuple:
            if view in probed:
                return probed[view]
            i = index[view]
            return (result.score[i], None if result.probability is None else result.probability[i],
                    result.relevance[i], embeddings[i])

        def score(probes: Sequence[CandidateView]) -> tuple[np.ndarray, np.ndarray]:
            new = [v for v in dict.fromkeys(probes) if v not in probed and v not in index]
            if new:
                prepared, embedded = memory.probes.get(memory, new)
                fresh = memory.model.score(prepared, [result.question])
                probability = repeat(None) if fresh.probability is None else fresh.probability[0]
                probed.update(zip(new, zip(fresh.score[0], probability, fresh.relevance(on)[0], embedded)))
            rows = [known(v) for v in probes]
            return np.array([r[2] for r in rows]), np.stack([r[3] for r in rows])

        chosen = list(result.selection.indices)
        taken = set(chosen)
        order = [int(i) for i in np.argsort(-result.relevance, kind="stable") if i not in taken]
        refined = refine_views(result.chosen, result.relevance[chosen], embeddings[chosen], score,
                               self.config.refine, self.config.selector.tau,
                               Reserve(result.views, result.relevance, embeddings, order))
        final = [known(v) for v in refined.views]
        return RefinedViews(refined.views, np.array([f[0] for f in final]),
                            None if result.probability is None else np.array([f[1] for f in final]),
                            refined.moves, refined.probed, refined.origins)

    def _scores(self, memory: EpisodeMemory, questions: list[str], cache) -> Scores:
        shortlist = self.config.shortlist
        if cache is None:
            return memory.score(questions, shortlist)
        key = memory.score_key(shortlist)
        cached = [cache.get(key, q) for q in questions]
        todo = [q for q, c in zip(questions, cached) if c is None]
        fresh = iter(memory.score(todo, shortlist).split()) if todo else iter(())
        rows = []
        for question, hit in zip(questions, cached):
            if hit is None:
                hit = next(fresh)
                cache.put(key, question, hit)
            rows.append(hit)
        return Scores.stack(rows)

    def materialize(self, episode: Episode, result: SelectionResult) -> list[np.ndarray]:
        """The selected (refined, when the method refines) views' pixels, in selection order, at answer resolution
        (views of the configured size and interpolation, decoded as the memory decodes them, or whole frames)."""
        start = time.perf_counter()
        pixels = self.view_pixels(episode, result.selected)
        result.seconds["materialization"] = time.perf_counter() - start
        return pixels

    def view_pixels(self, episode: Episode, views: Sequence[CandidateView]) -> list[np.ndarray]:
        """Any views of the episode (candidates or refined ones) as the answerer gets them: the method's view
        size and interpolation, decoded as the memory decodes them."""
        return materialize(episode, views, self.face_size(episode), self.config.interpolation,
                           self.settings(episode).decode_fov)
