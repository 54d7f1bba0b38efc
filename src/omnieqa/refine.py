"""Question-conditioned view refinement: move each selected view towards where the question's evidence is.

The six fixed faces split objects at their seams and rarely point where a question needs to look (the paper's
stated limitation). After selection, each chosen view's yaw, pitch and field of view are searched near where it
looks, coarse to fine (`RefineConfig`): each view is first set into `fov_range` (60 degrees by default, where a
view's probability says best where the evidence is); then at every step size s of `steps` it is turned by -s, 0
or +s in yaw and in pitch (8 turns), then its fov narrowed or widened by s within the range. Each round's moved
views of all K are encoded in one batch (kept in the memory's view store, so a view is encoded once per memory)
and scored against the question, and each view takes its best move when that raises its match probability by
more than `min_gain`. Then each view is framed: widened to `frame_fov` (120 degrees by default) where it looks.

Refinement never loses what the selector chose: each chosen view's region, the cone of `keep_deg` (25 degrees by
default, at most its half fov) around its axis, stays inside the view it becomes once framed. A move that would
turn the region out of the framed view is never probed, whatever the model's probability says, so an object
whole in the middle of a chosen face stays whole however badly the model locates it. With the defaults (a
120-degree frame, 25 degrees kept) a framed view may look at most about 35 degrees away from its chosen face's
axis, so the 45-degree turns are never probed and the search settles within one 15-degree turn of the chosen
view (enough for a framed view to hold whole an object of 25 degrees on the seam beside the face); the 45-degree
step serves searches that keep less (`keep_deg` None or smaller).

Views that the search brings to one place are merged (`merge_deg`, 40 degrees): of two views of one frame whose
axes end at most merge_deg apart, the more probable stays, in the earlier slot, when it holds the regions of
both; the freed slot goes to the next candidate in the selector's relevance order (the `Reserve` the pipeline
passes) that looks at no place a view already looks at and passes DAGS's test (similarity below tau to every
view), searched the same way; at most K - 1 slots are refilled, and if the reserve runs dry the merged views come
back.

A move, entering the range and framing included, is taken only if it keeps DAGS's diversity constraint among the
refined views: the moved view's cosine similarity to every other chosen view stays below tau, or at least no
higher than it was (a relaxed DAGS selection may start above tau). The one exception is framing a view whose
kept region only its framed view holds: it is framed whatever tau says. Whole perspective frames cannot turn, and
are kept as they are.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable, Sequence

import numpy as np

from .config import RefineConfig
from .layouts import ViewSpec
from .projection.coverage import contains_cone
from .projection.geometry import camera_rotation
from .views import CandidateView


@dataclass(frozen=True)
class Refinement:
    """The refined views in selection order, with their relevance (what the selector thresholds) and (K, D)
    embeddings; `origins` the view each was refined from (a chosen one, or a reserve candidate that took a merged
    view's slot); `moves` counts the moves taken, `probed` the views scored."""

    views: tuple[CandidateView, ...]
    relevance: np.ndarray
    embeddings: np.ndarray
    moves: int
    probed: int
    origins: tuple[CandidateView, ...] = ()


@dataclass(frozen=True)
class Reserve:
    """The candidates a merged view's slot may go to: `order` indexes `views` (N), `relevance` (N,) and their
    L2-normalised `embeddings` (N, D) in the order they are offered (the selector's relevance order, the chosen
    left out)."""

    views: Sequence[CandidateView]
    relevance: np.ndarray
    embeddings: np.ndarray
    order: Sequence[int]


#: scores views: (relevance (P,), embeddings (P, D)) of the given views
Scorer = Callable[[Sequence[CandidateView]], tuple[np.ndarray, np.ndarray]]


def turns(spec: ViewSpec, step: float) -> list[ViewSpec]:
    """The 8 views turned by -step, 0 or +step degrees in yaw and in pitch from `spec` (pitch clamped to the
    poles, repeats and `spec` itself left out)."""
    yaw, pitch, fov = spec.angles
    moved = [ViewSpec(yaw + dy * step, min(90.0, max(-90.0, pitch + dp * step)), fov)
             for dp in (-1, 0, 1) for dy in (-1, 0, 1) if dy or dp]
    return [v for v in dict.fromkeys(moved) if v != spec]


def zooms(spec: ViewSpec, step: float, fov_range: tuple[float, float]) -> list[ViewSpec]:
    """`spec` with its fov narrowed and widened by step degrees, clamped to fov_range (repeats left out)."""
    yaw, pitch, fov = spec.angles
    moved = [ViewSpec(yaw, pitch, min(fov_range[1], max(fov_range[0], fov + d * step))) for d in (-1, 1)]
    return [v for v in dict.fromkeys(moved) if v != spec]


def into_range(spec: ViewSpec, fov_range: tuple[float, float]) -> list[ViewSpec]:
    """`spec` with its fov clamped into fov_range, the view the search starts from ([] when it is in range)."""
    yaw, pitch, fov = spec.angles
    moved = ViewSpec(yaw, pitch, min(fov_range[1], max(fov_range[0], fov)))
    return [moved] if moved != spec else []


def refine_views(views: Sequence[CandidateView], relevance: np.ndarray, embeddings: np.ndarray, score: Scorer,
                 config: RefineConfig, tau: float, reserve: Reserve | None = None) -> Refinement:
    """Refine `views` (selection order) whose relevance (K,) and L2-normalised embeddings (K, D) are given;
    `score` scores any views of the episode; with a `reserve` (and `config.merge_deg`), views that end looking
    at the same place are merged and the freed slots refilled from it. See the module docstring.

    With `config.keep_deg`, every view given keeps its region (`kept_region`) in some returned view of its frame,
    whatever `score` says: moves that would lose a slot's regions are never probed, and two views merge only when
    the one that stays holds both's regions."""
    views, origins = list(views), list(views)
    kept = [[v] for v in views]  # the views whose regions each slot must keep in sight
    relevance = np.asarray(relevance, np.float64).copy()
    embeddings = np.asarray(embeddings, np.float64).copy()
    moves = probed = 0

    def keeps(spec: ViewSpec, slot: list[CandidateView], framed: bool = True) -> bool:
        return all(keeps_region(spec, origin, config, framed) for origin in slot)

    def round_(moved, gain: float | None, movable: Sequence[int], forced: frozenset[int] = frozenset()) -> None:
        """Probe the `movable` views' `moved` views in one batch; each takes its best admissible one (a `forced`
        view its best, whatever DAGS's diversity constraint says)."""
        nonlocal moves, probed
        probes = {i: [CandidateView.looking(views[i].frame, s) for s in moved(views[i].spec) if keeps(s, kept[i])]
                  for i in movable if views[i].face is not None}
        flat = [p for i in probes for p in probes[i]]
        if not flat:
            return
        probe_relevance, probe_embeddings = score(flat)
        probe_embeddings = np.asarray(probe_embeddings, np.float64)
        start = 0
        for i, candidates in probes.items():
            rows = range(start, start + len(candidates))
            start += len(candidates)
            best = _best_move(i, rows, relevance, embeddings, probe_relevance, probe_embeddings, gain,
                              np.inf if i in forced else tau)
            if best is not None:
                views[i] = candidates[best - rows.start]
                relevance[i] = probe_relevance[best]
                embeddings[i] = probe_embeddings[best]
                moves += 1
        probed += len(flat)

    def search(movable: Sequence[int]) -> None:
        # the search compares views of fov_range only: its start is set into the range whatever its probability
        round_(lambda v: into_range(v, config.fov_range), None, movable)
        for step in config.steps:
            round_(lambda v: turns(v, step), config.min_gain, movable)
            round_(lambda v: zooms(v, step, config.fov_range), config.min_gain, movable)

    def joinable(i: int, j: int) -> bool:
        return keeps(views[i].spec, kept[j]) and keeps(views[j].spec, kept[i])

    search(range(len(views)))
    if config.merge_deg is not None and reserve is not None and len(views) > 1:
        k, offered, spare = len(views), iter(reserve.order), []
        budget = k - 1  # slots refilled in all, each searched once: probes at most double
        while budget > 0:
            groups = _merged(views, relevance, config.merge_deg, joinable)
            if len(groups) == len(views):
                break
            keep = list(groups)
            spare += [(views[i], relevance[i], embeddings[i], origins[i], kept[i]) for i in range(len(views))
                      if i not in groups]
            kept = [[o for m in groups[i] for o in kept[m]] for i in keep]
            views, origins = [views[i] for i in keep], [origins[i] for i in keep]
            relevance, embeddings = relevance[keep], embeddings[keep]
            added = _refill(views, embeddings, offered, reserve, min(k - len(views), budget), config.merge_deg, tau)
            if not added:
                break
            budget -= len(added)
            views += [reserve.views[c] for c in added]
            origins += [reserve.views[c] for c in added]
            kept += [[reserve.views[c]] for c in added]
            relevance = np.concatenate([relevance, reserve.relevance[added]])
            embeddings = np.vstack([embeddings, reserve.embeddings[added]])
            search(range(len(views) - len(added), len(views)))
        for view, rel, emb, origin, slot in spare[:k - len(views)]:  # the reserve ran dry: merged views come back
            views.append(view)
            origins.append(origin)
            kept.append(slot)
            relevance = np.append(relevance, rel)
            embeddings = np.vstack([embeddings, emb])
    # a view whose kept regions only its framed view holds is framed whatever its similarity to the others: what
    # the selector chose outranks the diversity constraint among refined views
    unframed = frozenset(i for i in range(len(views)) if not keeps(views[i].spec, kept[i], framed=False))
    round_(lambda v: [framed] if (framed := final_view(v, config)) != v else [], None, range(len(views)), unframed)
    return Refinement(tuple(views), relevance, embeddings, moves, probed, tuple(origins))


def final_view(spec: ViewSpec, config: RefineConfig) -> ViewSpec:
    """The view a searched view ends as: widened to `config.frame_fov` when narrower."""
    if config.frame_fov is None or spec.fov_deg >= config.frame_fov:
        return spec
    return ViewSpec(spec.yaw_deg, spec.pitch_deg, config.frame_fov)


def kept_region(origin: ViewSpec, config: RefineConfig) -> tuple[np.ndarray, float] | None:
    """(axis (3,), radius in degrees) of the cone around a view's axis that its refined view must keep in sight:
    `config.keep_deg`, at most the view's own half fov (None: nothing is kept)."""
    if config.keep_deg is None:
        return None
    return _axis(origin), min(config.keep_deg, origin.fov_deg / 2.0)


def keeps_region(spec: ViewSpec, origin: CandidateView, config: RefineConfig, framed: bool = True) -> bool:
    """Whether `spec`, once framed (`final_view`; as it is, with framed False), still shows the kept region of
    `origin` (a whole frame has none: it is never moved)."""
    region = None if origin.face is None else kept_region(origin.spec, config)
    view = final_view(spec, config) if framed else spec
    return region is None or contains_cone(region[0], region[1], *view.angles)


@lru_cache(maxsize=4096)
def _axis(spec: ViewSpec) -> np.ndarray:
    return camera_rotation(spec.yaw_deg, spec.pitch_deg)[:, 2]


def _same_place(a: CandidateView, b: CandidateView, merge_deg: float) -> bool:
    """Whether two views look at the same place: one frame, axes at most merge_deg apart (whole frames never)."""
    return a.frame == b.frame and a.face is not None and b.face is not None and \
        float(_axis(a.spec) @ _axis(b.spec)) >= np.cos(np.radians(merge_deg)) - 1e-12


def _merged(views: Sequence[CandidateView], relevance: np.ndarray, merge_deg: float,
            joinable: Callable[[int, int], bool]) -> dict[int, list[int]]:
    """{the view that stays: the views it absorbed, itself included}, slot by slot, when each view absorbs the
    later ones that look at the same place and are `joinable` with every view of its group: the most relevant of a
    group stays, in the group's first slot."""
    groups, dropped = {}, set()
    for i in range(len(views)):
        if i in dropped:
            continue
        group = [i]
        for j in range(i + 1, len(views)):
            if j not in dropped and _same_place(views[i], views[j], merge_deg) and all(joinable(m, j) for m in group):
                dropped.add(j)
                group.append(j)
        groups[max(group, key=lambda m: (relevance[m], -m))] = group
    return groups


def _refill(views: list[CandidateView], embeddings: np.ndarray, offered, reserve: Reserve, n: int,
            merge_deg: float, tau: float) -> list[int]:
    """The next n reserve candidates from `offered` that look at no place a view (or an earlier pick) looks at
    and keep DAGS's test (cosine similarity below tau to each); fewer when the reserve runs dry."""
    picked: list[int] = []
    for c in offered:
        sims = np.concatenate([embeddings @ reserve.embeddings[c], reserve.embeddings[picked] @ reserve.embeddings[c]])
        if len(sims) and sims.max() >= tau:  # DAGS's test first: one product, and most fail it in a long episode
            continue
        if not any(_same_place(reserve.views[c], v, merge_deg) for v in [*views, *(reserve.views[p] for p in picked)]):
            picked.append(c)
            if len(picked) == n:
                break
    return picked


def _best_move(i: int, rows: range, relevance: np.ndarray, embeddings: np.ndarray, probe_relevance: np.ndarray,
               probe_embeddings: np.ndarray, min_gain: float | None, tau: float) -> int | None:
    """The probe row that view i moves to: the most relevant that gains more than min_gain (any, for None) and
    keeps the diversity constraint against the other views (as they stand now), or None."""
    others = np.delete(embeddings, i, axis=0)
    current_sim = float(np.max(others @ embeddings[i])) if len(others) else -np.inf
    best = None
    for row in rows:
        if min_gain is not None and probe_relevance[row] <= relevance[i] + min_gain:
            continue
        sim = float(np.max(others @ probe_embeddings[row])) if len(others) else -np.inf
        if (sim < tau or sim <= current_sim) and (best is None or probe_relevance[row] > probe_relevance[best]):
            best = row
    return best
