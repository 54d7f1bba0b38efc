"""Question-conditioned view refinement: move each selected view towards where the question's evidence is.

Why: the six fixed faces split objects at their seams and rarely point where a question needs to look (the
paper's stated limitation). What: after selection, each chosen view's yaw, pitch and field of view are searched
near where it looks, coarse to fine (`RefineConfig`), by the match probability of the question; views that end
looking at one place are merged and their freed slots refilled from the selector's reserve; each view is then
framed wider. Two guarantees bound the search: each chosen view's central region stays in the view it becomes,
and every move keeps DAGS's diversity constraint among the refined views. docs/refine.md gives the rules step
by step and how they were chosen.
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
    return list(_turns(spec, step))


@lru_cache(maxsize=4096)  # every question that refines a view turns it the same ways
def _turns(spec: ViewSpec, step: float) -> tuple[ViewSpec, ...]:
    yaw, pitch, fov = spec.angles
    moved = [ViewSpec(yaw + dy * step, min(90.0, max(-90.0, pitch + dp * step)), fov)
             for dp in (-1, 0, 1) for dy in (-1, 0, 1) if dy or dp]
    return tuple(v for v in dict.fromkeys(moved) if v != spec)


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
    slots = _Slots(list(views), list(views), [[v] for v in views], np.asarray(relevance, np.float64).copy(),
                   np.asarray(embeddings, np.float64).copy(), score, config, tau)
    slots.search(range(len(views)))
    if config.merge_deg is not None and reserve is not None and len(views) > 1:
        slots.merge(reserve)
    slots.frame()
    return Refinement(tuple(slots.views), slots.relevance, slots.embeddings, slots.moves, slots.probed,
                      tuple(slots.origins))


@dataclass
class _Slots:
    """The K slots being refined: each slot's view, the view it came from (`origins`), the views whose regions it
    must keep in sight (`kept`), its relevance (K,) and embedding (K, D); and the moves taken and views probed."""

    views: list[CandidateView]
    origins: list[CandidateView]
    kept: list[list[CandidateView]]
    relevance: np.ndarray
    embeddings: np.ndarray
    score: Scorer
    config: RefineConfig
    tau: float
    moves: int = 0
    probed: int = 0

    def keeps(self, spec: ViewSpec, slot: list[CandidateView], framed: bool = True) -> bool:
        return all(keeps_region(spec, origin, self.config, framed) for origin in slot)

    def joinable(self, i: int, j: int) -> bool:
        """Whether slots i and j may merge: each one's view keeps the other's regions."""
        return self.keeps(self.views[i].spec, self.kept[j]) and self.keeps(self.views[j].spec, self.kept[i])

    def probe(self, moved: Callable[[ViewSpec], list[ViewSpec]], gain: float | None, movable: Sequence[int],
              forced: frozenset[int] = frozenset()) -> None:
        """Probe the `movable` views' `moved` views in one batch; each takes its best admissible one (a `forced`
        view its best, whatever DAGS's diversity constraint says)."""
        probes = {i: [CandidateView.looking(self.views[i].frame, s) for s in moved(self.views[i].spec)
                      if self.keeps(s, self.kept[i])]
                  for i in movable if self.views[i].face is not None}
        flat = [p for i in probes for p in probes[i]]
        if not flat:
            return
        probe_relevance, probe_embeddings = self.score(flat)
        probe_embeddings = np.asarray(probe_embeddings, np.float64)
        start = 0
        for i, candidates in probes.items():
            rows = range(start, start + len(candidates))
            start += len(candidates)
            best = _best_move(i, rows, self.relevance, self.embeddings, probe_relevance, probe_embeddings, gain,
                              np.inf if i in forced else self.tau)
            if best is not None:
                self.views[i] = candidates[best - rows.start]
                self.relevance[i] = probe_relevance[best]
                self.embeddings[i] = probe_embeddings[best]
                self.moves += 1
        self.probed += len(flat)

    def search(self, movable: Sequence[int]) -> None:
        """The coarse-to-fine search of the `movable` slots: into the range, then turns and zooms per step."""
        config = self.config
        # the search compares views of fov_range only: its start is set into the range whatever its probability
        self.probe(lambda v: into_range(v, config.fov_range), None, movable)
        for step in config.steps:
            self.probe(lambda v: turns(v, step), config.min_gain, movable)
            self.probe(lambda v: zooms(v, step, config.fov_range), config.min_gain, movable)

    def merge(self, reserve: Reserve) -> None:
        """Merge the slots that look at one place and refill the freed ones from `reserve`, each refill searched;
        at most K - 1 refills in all (probes at most double); when the reserve runs dry the merged views return."""
        k, offered, spare = len(self.views), iter(reserve.order), []
        budget = k - 1
        while budget > 0:
            groups = _merged(self.views, self.relevance, self.config.merge_deg, self.joinable)
            if len(groups) == len(self.views):
                break
            spare += self._keep_groups(groups)
            added = _refill(self.views, self.embeddings, offered, reserve, min(k - len(self.views), budget),
                            self.config.merge_deg, self.tau)
            if not added:
                break
            budget -= len(added)
            for c in added:
                self._append(reserve.views[c], reserve.views[c], [reserve.views[c]], reserve.relevance[c],
                             reserve.embeddings[c])
            self.search(range(len(self.views) - len(added), len(self.views)))
        for view, relevance, embedding, origin, kept in spare[:k - len(self.views)]:
            self._append(view, origin, kept, relevance, embedding)

    def _keep_groups(self, groups: dict[int, list[int]]) -> list[tuple]:
        """Keep one slot per merged group (`_merged`), holding its group's regions; returns the dropped slots as
        (view, relevance, embedding, origin, kept)."""
        keep = list(groups)
        dropped = [(self.views[i], self.relevance[i], self.embeddings[i], self.origins[i], self.kept[i])
                   for i in range(len(self.views)) if i not in groups]
        self.kept = [[o for m in groups[i] for o in self.kept[m]] for i in keep]
        self.views, self.origins = [self.views[i] for i in keep], [self.origins[i] for i in keep]
        self.relevance, self.embeddings = self.relevance[keep], self.embeddings[keep]
        return dropped

    def _append(self, view: CandidateView, origin: CandidateView, kept: list[CandidateView], relevance: float,
                embedding: np.ndarray) -> None:
        self.views.append(view)
        self.origins.append(origin)
        self.kept.append(kept)
        self.relevance = np.append(self.relevance, relevance)
        self.embeddings = np.vstack([self.embeddings, embedding])

    def frame(self) -> None:
        """Widen every view to its framed view (`final_view`)."""
        # a view whose kept regions only its framed view holds is framed whatever its similarity to the others:
        # what the selector chose outranks the diversity constraint among refined views
        unframed = frozenset(i for i in range(len(self.views))
                             if not self.keeps(self.views[i].spec, self.kept[i], framed=False))
        self.probe(lambda v: [framed] if (framed := final_view(v, self.config)) != v else [], None,
                   range(len(self.views)), unframed)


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


# a pure function of its (hashable) arguments, asked ~100 times a question and again for the same probes by every
# question whose chosen views are the same: kept, as a warm question's search costs little else
@lru_cache(maxsize=1 << 16)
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
