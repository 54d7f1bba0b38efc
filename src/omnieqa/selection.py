"""Selectors: which K of N candidate views to answer from. Pure functions over NumPy arrays.

Every selector returns a `Selection`: candidate indices in selection order and the fallback that fired (DAGS only).
Ties in relevance break towards the lower index (the earlier view).
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np

from .errors import ParameterError

FALLBACKS = ("uniform", "relaxed", "low", "fill")


@dataclass(frozen=True)
class Selection:
    """indices: chosen candidates in selection order; fallback: the last DAGS fallback used, or None."""

    indices: tuple[int, ...]
    fallback: str | None = None


def _check_scores(scores) -> np.ndarray:
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 1 or scores.size == 0:
        raise ValueError(f"scores must be a non-empty 1-d array, got shape {scores.shape}")
    if not np.all(np.isfinite(scores)):
        bad = int(np.flatnonzero(~np.isfinite(scores))[0])
        raise ValueError(f"scores must be finite; candidate {bad} has {scores[bad]}")
    return scores


def _check_k(k: int) -> int:
    if int(k) != k or k < 1:
        raise ParameterError(f"k must be an integer >= 1, got {k}")
    return int(k)


def _check_embeddings(embeddings, n: int) -> np.ndarray:
    emb = np.asarray(embeddings, dtype=np.float64)
    if emb.ndim != 2 or emb.shape[0] != n:
        raise ValueError(f"embeddings must be ({n}, D) for {n} scores, got shape {emb.shape}")
    squared = np.einsum("ij,ij->i", emb, emb)  # one pass, no temporaries; a NaN or inf anywhere shows here
    if not np.all(np.isfinite(squared)):
        raise ValueError("embeddings must be finite")
    if np.any(squared == 0):
        raise ValueError(f"embedding {int(np.flatnonzero(squared == 0)[0])} is zero; it has no direction")
    return emb if np.all(np.abs(squared - 1.0) < 2e-6) else emb / np.sqrt(squared)[:, None]


def _by_score(scores: np.ndarray, among: np.ndarray | None = None) -> list[int]:
    """Indices in descending score order, ties by lower index."""
    idx = np.arange(scores.size) if among is None else np.asarray(among)
    return [int(i) for i in idx[np.lexsort((idx, -scores[idx]))]]


def uniform(n: int, k: int) -> Selection:
    """min(k, n) indices evenly spaced in time order, round(linspace(0, n - 1, k)) as OpenEQA samples frames."""
    k = _check_k(k)
    if n < 1:
        raise ParameterError(f"n must be >= 1, got {n}")
    return Selection(tuple(int(i) for i in np.round(np.linspace(0, n - 1, min(k, n))).astype(int)))


def top_k(scores, k: int) -> Selection:
    """The min(k, N) highest-scoring candidates."""
    scores = _check_scores(scores)
    return Selection(tuple(_by_score(scores)[:_check_k(k)]))


def dags(scores, embeddings, k: int, gamma: float = 0.1, tau: float = 0.97) -> Selection:
    """Diversity-Aware Greedy Selection, Algorithm 1 of the paper, with its fallbacks.

    Candidates scoring >= gamma (C_high) are walked in descending score order; one joins S only if its cosine
    similarity to every member of S is below tau, else it goes to R. Fallbacks: `uniform` when C_high is empty;
    `relaxed`, S still short: fill from R in score order; `low`, still short: C_low in score order under the same
    diversity constraint; `fill`, still short: the best remaining candidates, so exactly min(k, N) come back.
    """
    scores = _check_scores(scores)
    emb = _check_embeddings(embeddings, scores.size)
    k = min(_check_k(k), scores.size)
    high = np.flatnonzero(scores >= gamma)
    if high.size == 0:
        return Selection(uniform(scores.size, k).indices, "uniform")
    chosen: list[int] = []
    rejected: list[int] = []
    # max_sim[i]: the largest cosine similarity of candidate i to any member of S, kept up to date as S grows,
    # so each diversity test is one lookup instead of a product with all of S.
    max_sim = np.full(scores.size, -np.inf)

    def add(i: int) -> None:
        chosen.append(i)
        np.maximum(max_sim, emb @ emb[i], out=max_sim)

    for i in _by_score(scores, high):
        if not chosen or max_sim[i] < tau:
            add(i)
        else:
            rejected.append(i)
        if len(chosen) >= k:
            return Selection(tuple(chosen))
    fallback = None
    if rejected:
        for i in rejected[:k - len(chosen)]:
            add(i)
        fallback = "relaxed"
    if len(chosen) < k:
        for i in _by_score(scores, np.flatnonzero(scores < gamma)):
            if len(chosen) >= k:
                break
            if max_sim[i] < tau:
                add(i)
                fallback = "low"
    if len(chosen) < k:
        taken = set(chosen)
        chosen += [i for i in _by_score(scores) if i not in taken][:k - len(chosen)]
        fallback = "fill"
    return Selection(tuple(chosen), fallback)


def mmr(scores, embeddings, k: int, lam: float = 0.5) -> Selection:
    """Maximal marginal relevance (the supplementary's equation): repeatedly take
    argmax_c [lam * r_c - (1 - lam) * max_{s in S} sim(e_c, e_s)], the max over an empty S being 0."""
    scores = _check_scores(scores)
    emb = _check_embeddings(embeddings, scores.size)
    k = min(_check_k(k), scores.size)
    if not 0.0 <= lam <= 1.0:
        raise ParameterError(f"lam must be in [0, 1], got {lam}")
    chosen: list[int] = []
    max_sim = np.full(scores.size, -np.inf)  # similarities may be negative: no floor at 0
    available = np.ones(scores.size, dtype=bool)
    for _ in range(k):
        penalty = max_sim if chosen else 0.0
        value = np.where(available, lam * scores - (1.0 - lam) * penalty, -np.inf)
        best = int(np.argmax(value))  # argmax returns the first maximum: ties to the lower index
        chosen.append(best)
        available[best] = False
        max_sim = np.maximum(max_sim, emb @ emb[best])
    return Selection(tuple(chosen))
