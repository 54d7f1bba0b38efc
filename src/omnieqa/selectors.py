"""The selectors of `omnieqa.selection` as entries of `omnieqa.registry` (kind "selector"), configured by
`config.SelectorConfig`, and `run_selector`, which applies the configured one to a question's candidates."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from . import registry
from .config import PresetError, SelectorConfig
from .selection import Selection, dags, mmr, top_k, uniform
from .views import CandidateView, view_layout


@dataclass(frozen=True)
class Candidates:
    """What a selector chooses from: `n` candidates, where they sit (`layout`: (N,) frame index and (N,) whether
    horizontal, or (None, None) to spread over indices), their relevance (N,) and embeddings (N, D) when a model
    scored them, and the model's redundancy map (or None)."""

    n: int
    layout: tuple[np.ndarray | None, np.ndarray | None]
    relevance: np.ndarray | None
    embeddings: np.ndarray | None
    redundancy: object = None

    def scored(self, selector: str) -> np.ndarray:
        """The relevance, which every selector but uniform needs."""
        if self.relevance is None:
            raise PresetError(f"selector {selector} needs relevance scores: give the method a model")
        return self.relevance


def run_selector(config: SelectorConfig, views: Sequence[CandidateView], k: int,
                 relevance: np.ndarray | None = None, embeddings: np.ndarray | None = None,
                 redundancy=None) -> Selection:
    """Apply the configured selector (looked up by name in the registry) to the candidates `views`, told each
    one's frame and whether it is horizontal unless `config.uniform` is "index"; MMR weighs `redundancy` (the
    model's map, or None) of the cosine unless `config.similarity` is "cosine"."""
    entry = registry.get("selector", config.name)
    layout = view_layout(views) if config.uniform == "temporal" else (None, None)
    return entry.build(config, Candidates(len(views), layout, relevance, embeddings, redundancy), k)


def _uniform(config: SelectorConfig, candidates: Candidates, k: int) -> Selection:
    return uniform(candidates.n, k, *candidates.layout)


def _top_k(config: SelectorConfig, candidates: Candidates, k: int) -> Selection:
    return top_k(candidates.scored(config.name), k, *candidates.layout)


def _dags(config: SelectorConfig, candidates: Candidates, k: int) -> Selection:
    return dags(candidates.scored(config.name), candidates.embeddings, k, config.gamma, config.tau,
                *candidates.layout)


def _mmr(config: SelectorConfig, candidates: Candidates, k: int) -> Selection:
    redundancy = candidates.redundancy if config.similarity == "redundancy" else None
    return mmr(candidates.scored(config.name), candidates.embeddings, k, config.lam, *candidates.layout,
               redundancy=redundancy)


registry.builtin("selector", "uniform", SelectorConfig, _uniform, "no relevance model",
                  "K candidates spread in time (a horizontal view from each moment) or over the indices")
registry.builtin("selector", "top_k", SelectorConfig, _top_k, "a relevance model's scores",
                  "the K most relevant candidates")
registry.builtin("selector", "dags", SelectorConfig, _dags, "a relevance model's scores and view embeddings",
                  "the paper's Diversity-Aware Greedy Selection: relevance above gamma, cosine to kept views "
                  "below tau, with its three fallbacks")
registry.builtin("selector", "mmr", SelectorConfig, _mmr, "a relevance model's scores and view embeddings "
                  "(its redundancy map where it has one)", "maximal marginal relevance, lam weighing relevance "
                  "against similarity to the chosen views")
