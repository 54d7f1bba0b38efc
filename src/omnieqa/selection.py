"""Selectors: which K of N candidate views to answer from. Pure functions over NumPy arrays.

Every selector returns a `Selection`: candidate indices in selection order, the fallback that fired and the
candidates tau turned away (DAGS only).

A selector may be told where its candidates sit: `frames` (N,), the time position of each candidate's frame, and
`horizontal` (N,) bool, whether it looks sideways (a front, right, back or left face, or a whole perspective
frame) rather than at the ceiling or floor. Then uniform sampling is temporal: K moments evenly in time and from
each a horizontal view (front, right, back, left in turn; see `uniform`), and ties in relevance (all-equal scores,
a degenerate model) break towards that same spread of horizontal views. Without them, uniform sampling spreads over
the candidate indices and ties break towards the lower index (the earlier view): the literal reading.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import ParameterError

FALLBACKS = ("uniform-temporal", "uniform-index", "relaxed", "low", "fill")


@dataclass(frozen=True)
class Selection:
    """indices: chosen candidates in selection order; fallback: the last DAGS fallback used, or None; rejected:
    (candidate, chosen) for each candidate DAGS's diversity test turned away, in the order they were tested, with
    the chosen candidate it was most similar to then (the relaxed fallback may take some of them after all)."""

    indices: tuple[int, ...]
    fallback: str | None = None
    rejected: tuple[tuple[int, int], ...] = ()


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


_last_checked: tuple | None = None  # (weak reference to the last read-only input, its checked form)


def _forget_checked(ref: weakref.ref) -> None:
    """The last read-only input is gone: so goes its checked form (120 MB for 20k views of BLIP-2)."""
    global _last_checked
    if _last_checked is not None and _last_checked[0] is ref:
        _last_checked = None


def _check_embeddings(embeddings, n: int) -> np.ndarray:
    """(N, D) float64 unit rows of `embeddings`, checked. The checked form of a read-only array (a memory's
    embeddings, which every question selects with) is kept for the next call with that same array: converting
    20k views' embeddings to float64 and checking them took longer than the rest of DAGS."""
    global _last_checked
    last = _last_checked
    if last is not None and last[0]() is embeddings and last[1].shape[0] == n:
        return last[1]
    emb = np.asarray(embeddings, dtype=np.float64)
    if emb.ndim != 2 or emb.shape[0] != n:
        raise ValueError(f"embeddings must be ({n}, D) for {n} scores, got shape {emb.shape}")
    squared = np.einsum("ij,ij->i", emb, emb)  # one pass, no temporaries; a NaN or inf anywhere shows here
    if not np.all(np.isfinite(squared)):
        raise ValueError("embeddings must be finite")
    if np.any(squared == 0):
        raise ValueError(f"embedding {int(np.flatnonzero(squared == 0)[0])} is zero; it has no direction")
    checked = emb if np.all(np.abs(squared - 1.0) < 2e-6) else emb / np.sqrt(squared)[:, None]
    if isinstance(embeddings, np.ndarray) and not embeddings.flags.writeable:
        checked.setflags(write=False)
        _last_checked = (weakref.ref(embeddings, _forget_checked), checked)
    return checked


def earlier_similarity(embeddings, indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """For candidates `indices` in selection order: (K,) each one's largest cosine similarity to those before it
    (NaN for the first) and (K,) the position in `indices` of the one it is most similar to (-1 for the first),
    from (N, D) `embeddings` (normalised here if they are not)."""
    emb = _check_embeddings(np.asarray(embeddings)[list(indices)], len(indices))
    cos = emb @ emb.T
    earlier = np.array([int(np.argmax(cos[j, :j])) if j else -1 for j in range(len(indices))], dtype=int)
    return np.array([cos[j, e] if j else np.nan for j, e in enumerate(earlier)]), earlier


def _check_layout(frames, horizontal, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    if frames is None and horizontal is None:
        return None
    if frames is None or horizontal is None:
        raise ValueError("frames and horizontal go together: pass both or neither")
    frames, horizontal = np.asarray(frames), np.asarray(horizontal)
    if frames.shape != (n,) or horizontal.shape != (n,):
        raise ValueError(f"frames and horizontal must be ({n},) for {n} candidates, got {frames.shape} and "
                         f"{horizontal.shape}")
    if horizontal.dtype != bool:
        raise ValueError(f"horizontal must be a bool array, got {horizontal.dtype}")
    return frames, horizontal


def _by_score(scores: np.ndarray, rank: np.ndarray, among: np.ndarray | None = None) -> list[int]:
    """Indices in descending score order, ties by the lower `rank`."""
    idx = np.arange(scores.size) if among is None else np.asarray(among)
    return [int(i) for i in idx[np.lexsort((rank[idx], -scores[idx]))]]


def _spread_in_time(frames: np.ndarray, pool: np.ndarray, k: int) -> list[int]:
    """k of the candidates `pool` (indices in view order) spread over their frames: each round gives every frame
    that has a view left one more, the last round only round(linspace) of them; the j-th moment in time takes
    its frame's views in turn from the (j mod m)-th of its m views."""
    # not np.unique, whose first call imports numpy.ma (~15 ms of a command's start-up)
    moments = np.array(sorted(set(frames[pool].tolist())), dtype=frames.dtype)
    inverse = np.searchsorted(moments, frames[pool])
    # each moment's views in pool order, grouped by one stable sort rather than a scan of the pool per moment
    sizes = np.bincount(inverse)
    grouped = pool[np.argsort(inverse, kind="stable")]
    starts = np.cumsum(sizes) - sizes
    counts = np.zeros(moments.size, dtype=int)
    left = k
    while left:
        open_ = np.flatnonzero(counts < sizes)
        take = open_ if left >= open_.size else open_[np.round(np.linspace(0, open_.size - 1, left)).astype(int)]
        counts[take] += 1
        left -= take.size
    chosen, turn = [], 0
    for m in np.flatnonzero(counts):
        chosen += [int(grouped[starts[m] + (turn + j) % sizes[m]]) for j in range(counts[m])]
        turn += counts[m]
    return chosen


def uniform(n: int, k: int, frames=None, horizontal=None) -> Selection:
    """min(k, n) candidates evenly spread in time, in time order.

    Without a layout, round(linspace(0, n - 1, k)) over the indices, as OpenEQA samples frames. With one (see the
    module docstring), k moments evenly in time (round(linspace) over the distinct frames; when k exceeds them,
    every frame as often as it fits and the rest evenly) and from each a horizontal view, front, right, back and
    left in turn; when k exceeds the horizontal views, all of them and the rest from the others the same way.
    For whole perspective frames (all horizontal, one per frame) both readings agree."""
    k = _check_k(k)
    if n < 1:
        raise ParameterError(f"n must be >= 1, got {n}")
    layout = _check_layout(frames, horizontal, n)
    if layout is None:
        return Selection(tuple(int(i) for i in np.round(np.linspace(0, n - 1, min(k, n))).astype(int)))
    frames, horizontal = layout
    k = min(k, n)
    sideways = np.flatnonzero(horizontal)
    if k <= sideways.size:
        chosen = np.array(_spread_in_time(frames, sideways, k))
    else:
        chosen = np.concatenate([sideways, _spread_in_time(frames, np.flatnonzero(~horizontal), k - sideways.size)])
    return Selection(tuple(int(i) for i in chosen[np.lexsort((chosen, frames[chosen]))]))


def _tie_rank(n: int, k: int, layout: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """(N,) rank that breaks ties in relevance: the index without a layout; with one, the uniform temporal
    choice of k first, then the other horizontal views, then the rest, each in index order."""
    if layout is None:
        return np.arange(n)
    spread = np.array(uniform(n, k, *layout).indices, dtype=int)
    rest = np.argsort(~layout[1], kind="stable")
    rest = rest[~np.isin(rest, spread)]
    rank = np.empty(n, dtype=int)
    rank[np.concatenate([spread, rest])] = np.arange(n)
    return rank


def top_k(scores, k: int, frames=None, horizontal=None) -> Selection:
    """The min(k, N) highest-scoring candidates."""
    scores = _check_scores(scores)
    k = _check_k(k)
    rank = _tie_rank(scores.size, min(k, scores.size), _check_layout(frames, horizontal, scores.size))
    return Selection(tuple(_by_score(scores, rank)[:k]))


def dags(scores, embeddings, k: int, gamma: float = 0.1, tau: float = 0.97, frames=None,
         horizontal=None) -> Selection:
    """Diversity-Aware Greedy Selection, Algorithm 1 of the paper, with its fallbacks.

    Candidates scoring >= gamma (C_high) are walked in descending score order; one joins S only if its cosine
    similarity to every member of S is below tau, else it goes to R. Fallbacks: `uniform` when C_high is empty;
    `relaxed`, S still short: fill from R in score order; `low`, still short: C_low in score order under the same
    diversity constraint; `fill`, still short: the best remaining candidates, so exactly min(k, N) come back.
    The uniform fallback is `uniform-temporal` with a layout (frames, horizontal) and `uniform-index` without.
    """
    scores = _check_scores(scores)
    emb = _check_embeddings(embeddings, scores.size)
    k = min(_check_k(k), scores.size)
    if np.isnan(gamma) or np.isnan(tau):  # every comparison with NaN is false: no view would pass, silently
        raise ParameterError(f"gamma and tau must be numbers, got gamma {gamma}, tau {tau}")
    layout = _check_layout(frames, horizontal, scores.size)
    high = np.flatnonzero(scores >= gamma)
    if high.size == 0:
        return Selection(uniform(scores.size, k, frames, horizontal).indices,
                         "uniform-index" if layout is None else "uniform-temporal")
    rank = _tie_rank(scores.size, k, layout)
    kept = _DiverseSet(emb)
    rejected: list[int] = []
    for i in _by_score(scores, rank, high):
        if not kept.chosen or kept.max_sim[i] < tau:
            kept.add(i)
        else:
            rejected.append(i)
            kept.turn_away(i)
        if len(kept.chosen) >= k:
            return kept.selection(None)
    return kept.selection(_dags_fallbacks(kept, rejected, scores, rank, gamma, tau, k))


class _DiverseSet:
    """S of DAGS as it grows, over L2-normalised embeddings (N, D): the chosen candidates; `max_sim` (N,), each
    candidate's largest cosine similarity to any member of S, kept up to date as S grows so that each diversity
    test is one lookup instead of a product with all of S; and what tau did, for reports: (candidate, the chosen
    one it resembled) for each candidate turned away."""

    def __init__(self, emb: np.ndarray):
        self.emb = emb
        self.chosen: list[int] = []
        self.turned_away: list[tuple[int, int]] = []
        self.max_sim = np.full(emb.shape[0], -np.inf)

    def add(self, i: int) -> None:
        self.chosen.append(i)
        np.maximum(self.max_sim, self.emb @ self.emb[i], out=self.max_sim)

    def turn_away(self, i: int) -> None:
        self.turned_away.append((i, self.chosen[int(np.argmax(self.emb[self.chosen] @ self.emb[i]))]))

    def selection(self, fallback: str | None) -> Selection:
        return Selection(tuple(self.chosen), fallback, tuple(self.turned_away))


def _dags_fallbacks(kept: _DiverseSet, rejected: list[int], scores: np.ndarray, rank: np.ndarray, gamma: float,
                    tau: float, k: int) -> str | None:
    """Fill S up to k after the walk over C_high left it short (see `dags`); returns the last fallback used."""
    fallback = None
    if rejected:
        for i in rejected[:k - len(kept.chosen)]:
            kept.add(i)
        fallback = "relaxed"
    if len(kept.chosen) < k:
        for i in _by_score(scores, rank, np.flatnonzero(scores < gamma)):
            if len(kept.chosen) >= k:
                break
            if kept.max_sim[i] < tau:
                kept.add(i)
                fallback = "low"
            else:
                kept.turn_away(i)
    if len(kept.chosen) < k:
        taken = set(kept.chosen)
        kept.chosen += [i for i in _by_score(scores, rank) if i not in taken][:k - len(kept.chosen)]
        fallback = "fill"
    return fallback


def mmr(scores, embeddings, k: int, lam: float = 0.5, frames=None, horizontal=None, redundancy=None) -> Selection:
    """Maximal marginal relevance (the supplementary's equation): repeatedly take
    argmax_c [lam * r_c - (1 - lam) * max_{s in S} sim(e_c, e_s)], the max over an empty S being 0; a tied
    maximum goes to the lowest tie rank (see the module docstring). sim is the embeddings' cosine, or
    `redundancy(cosine)` when a map is given (a model's calibrated probability that one view shows what another
    shows, `omnieqa.models.calibration`), which puts the penalty on the relevance's probability scale."""
    scores = _check_scores(scores)
    emb = _check_embeddings(embeddings, scores.size)
    k = min(_check_k(k), scores.size)
    if not 0.0 <= lam <= 1.0:
        raise ParameterError(f"lam must be in [0, 1], got {lam}")
    rank = _tie_rank(scores.size, k, _check_layout(frames, horizontal, scores.size))
    chosen: list[int] = []
    max_sim = np.full(scores.size, -np.inf)  # similarities may be negative: no floor at 0
    available = np.ones(scores.size, dtype=bool)
    for _ in range(k):
        penalty = max_sim if chosen else 0.0
        value = np.where(available, lam * scores - (1.0 - lam) * penalty, -np.inf)
        tied = np.flatnonzero(value == value.max())
        best = int(tied[np.argmin(rank[tied])])
        chosen.append(best)
        available[best] = False
        sim = emb @ emb[best]
        max_sim = np.maximum(max_sim, sim if redundancy is None else redundancy(sim))
    return Selection(tuple(chosen))
