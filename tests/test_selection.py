"""Selectors against literal implementations of the paper's Algorithm 1 and MMR equation, and hand cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.config import SelectorConfig
from omnieqa.models.calibration import Calibration
from omnieqa.pipeline import run_selector
from omnieqa.projection import FACES
from omnieqa.selection import dags, mmr, top_k, uniform
from omnieqa.views import CandidateView, view_layout


def literal_uniform_temporal(frames, horizontal, K):
    """Uniform temporal sampling written out: K moments evenly in time, a horizontal view from each, faces in
    turn; the non-horizontal views only once every horizontal one is taken."""
    N = len(frames)
    K = min(K, N)
    sideways = [i for i in range(N) if horizontal[i]]
    others = [i for i in range(N) if not horizontal[i]]
    if K <= len(sideways):
        picked = literal_spread(frames, sideways, K)
    else:
        picked = sideways + literal_spread(frames, others, K - len(sideways))
    return sorted(picked, key=lambda i: (frames[i], i))


def literal_spread(frames, pool, K):
    moments = sorted({frames[i] for i in pool})
    views_at = {t: [i for i in pool if frames[i] == t] for t in moments}
    count = {t: 0 for t in moments}
    remaining = K
    while remaining > 0:
        still_open = [t for t in moments if count[t] < len(views_at[t])]
        if remaining >= len(still_open):
            this_round = still_open
        else:
            this_round = [still_open[int(round_half_even(x))] for x in np.linspace(0, len(still_open) - 1, remaining)]
        for t in this_round:
            count[t] += 1
        remaining -= len(this_round)
    picked, moment = [], 0
    for t in moments:
        for _ in range(count[t]):
            picked.append(views_at[t][moment % len(views_at[t])])
            moment += 1
    return picked


def literal_tie_rank(N, K, layout):
    """Ties in relevance: by index without a layout; with one, the uniform temporal K first, then the other
    horizontal views, then the rest."""
    if layout is None:
        return list(range(N))
    frames, horizontal = layout
    spread = literal_uniform_temporal(frames, horizontal, K)
    order = spread + [i for i in range(N) if horizontal[i] and i not in spread] + \
        [i for i in range(N) if not horizontal[i] and i not in spread]
    return [order.index(i) for i in range(N)]


def literal_dags(s, e, K, gamma, tau, layout=None):
    """Algorithm 1 written out step by step, with plain lists and loops; the uniform fallback temporal given a
    layout (frames, horizontal), over the indices without one. (S, fallback, turned away: (candidate, the member
    of S it was most similar to) for each candidate the diversity test failed, in test order)."""
    N = len(s)
    K = min(K, N)
    e = [np.asarray(v) / np.linalg.norm(v) for v in e]
    rank = literal_tie_rank(N, K, layout)

    def sim(a, b):
        return float(np.dot(e[a], e[b]))

    C_high = [i for i in range(N) if s[i] >= gamma]
    C_low = [i for i in range(N) if s[i] < gamma]
    if len(C_high) == 0:
        if layout is None:
            return [int(round_half_even(x)) for x in np.linspace(0, N - 1, K)], "uniform-index", []
        return literal_uniform_temporal(*layout, K), "uniform-temporal", []
    C_high.sort(key=lambda i: (-s[i], rank[i]))
    S, R, turned = [], [], []

    def most_like(c):
        sims = [sim(c, x) for x in S]
        return S[sims.index(max(sims))]

    for c in C_high:
        if len(S) == 0 or max(sim(c, x) for x in S) < tau:
            S.append(c)
        else:
            R.append(c)
            turned.append((c, most_like(c)))
        if len(S) >= K:
            return S, None, turned
    fallback = None
    for r in R:  # R is in score order already
        if len(S) >= K:
            break
        S.append(r)
        fallback = "relaxed"
    for c in sorted(C_low, key=lambda i: (-s[i], rank[i])):
        if len(S) >= K:
            break
        if max(sim(c, x) for x in S) < tau:
            S.append(c)
            fallback = "low"
        else:
            turned.append((c, most_like(c)))
    if len(S) < K:
        for c in sorted(range(N), key=lambda i: (-s[i], rank[i])):
            if len(S) >= K:
                break
            if c not in S:
                S.append(c)
                fallback = "fill"
    return S, fallback, turned


def round_half_even(x):
    return np.round(x)


def cube_layout(t, faces=FACES):
    views = [CandidateView(f, face) for f in range(t) for face in faces]
    return view_layout(views)


@st.composite
def layouts(draw, n):
    """None (the literal reading), whole frames (one view each), or cube faces of n // 6 frames (n a multiple
    of 6), some frames skipped in time."""
    kind = draw(st.sampled_from(["none", "frames", "cube"] if n % 6 == 0 else ["none", "frames"]))
    if kind == "none":
        return None
    t = n if kind == "frames" else n // 6
    gaps = np.cumsum(draw(st.lists(st.integers(1, 3), min_size=t, max_size=t)))
    if kind == "frames":
        return gaps, np.ones(n, dtype=bool)
    frames, horizontal = cube_layout(t)
    return gaps[frames], horizontal


@st.composite
def cases(draw, noises=(0.0, 0.01, 0.1, 1.0)):
    n = draw(st.sampled_from([6, 12, 18, 24]) if draw(st.booleans()) else st.integers(1, 24))
    k = draw(st.integers(1, 12))
    levels = draw(st.lists(st.sampled_from([0.0, 0.05, 0.1, 0.3, 0.5, 0.9, 1.0]), min_size=n, max_size=n))
    scores = np.array(levels) + np.array(draw(st.lists(st.sampled_from([0.0, 0.0, 1e-3]), min_size=n, max_size=n)))
    n_bases = draw(st.integers(1, 4))  # few bases: near-duplicate views force the fallbacks
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    bases = rng.normal(size=(n_bases, 8))
    noise = draw(st.sampled_from(noises))
    emb = bases[rng.integers(0, n_bases, n)] + noise * rng.normal(size=(n, 8))
    gamma = draw(st.sampled_from([0.0, 0.1, 0.5, 0.95, 2.0]))
    tau = draw(st.sampled_from([0.5, 0.9, 0.97, 0.999, 1.01]))
    return scores, emb, k, gamma, tau, draw(layouts(n))


@settings(max_examples=3000, deadline=None)
@given(cases())
def test_dags_equals_literal_algorithm_1(case):
    scores, emb, k, gamma, tau, layout = case
    got = dags(scores, emb, k, gamma, tau, *(layout or (None, None)))
    expected, fallback, turned = literal_dags(scores, emb, k, gamma, tau, layout)
    assert list(got.indices) == expected
    assert got.fallback == fallback
    # what tau did, as the report tells it: the same candidates turned away, each for a chosen view as similar as
    # the literal one (identical chosen views tie, and a matrix product may break the tie another way)
    assert [c for c, _ in got.rejected] == [c for c, _ in turned]
    unit = emb / np.linalg.norm(emb, axis=1, keepdims=True)
    for (c, like), (_, literal_like) in zip(got.rejected, turned):
        assert like in got.indices and abs(unit[c] @ unit[like] - unit[c] @ unit[literal_like]) < 1e-9
    assert len(got.indices) == min(k, len(scores)) and len(set(got.indices)) == len(got.indices)


def _unit(*vectors):
    return np.array(vectors, dtype=float)


def test_dags_no_fallback():
    scores = [0.9, 0.8, 0.2, 0.05]
    emb = _unit([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0])
    assert dags(scores, emb, 3) == dags(scores, emb, 3, 0.1, 0.97)
    sel = dags(scores, emb, 3)
    assert sel.indices == (0, 1, 2) and sel.fallback is None


def test_dags_uniform_when_nothing_passes_gamma():
    sel = dags([0.01] * 10, np.eye(10), 4)
    assert sel.indices == (0, 3, 6, 9) and sel.fallback == "uniform-index"


def test_dags_relaxed():
    # 0 and 1 are the same view; 2 passes gamma and is different: S = [0, 2], R = [1] fills the third slot
    sel = dags([0.9, 0.8, 0.5, 0.01], _unit([1, 0], [1, 0], [0, 1], [1, 1]), 3)
    assert sel.indices == (0, 2, 1) and sel.fallback == "relaxed"


def test_dags_low():
    # only 0 passes gamma; 1 (low) duplicates it, 2 (low) is diverse: S = [0], R = [], then C_low gives 2
    sel = dags([0.9, 0.05, 0.04], _unit([1, 0], [1, 0], [0, 1]), 2)
    assert sel.indices == (0, 2) and sel.fallback == "low"


def test_dags_fill():
    # every view is the same: relaxed gives 1, low adds nothing, the best remaining (2, then 3) fill up
    sel = dags([0.9, 0.8, 0.05, 0.04], _unit([1, 0], [1, 0], [1, 0], [1, 0]), 4)
    assert sel.indices == (0, 1, 2, 3) and sel.fallback == "fill"


def test_dags_k_larger_than_n_and_ties():
    sel = dags([0.5, 0.5, 0.5], np.eye(3), 10)
    assert sel.indices == (0, 1, 2) and sel.fallback is None


def literal_mmr(r, e, K, lam, layout=None, sim=lambda cosine: cosine):
    e = [np.asarray(v) / np.linalg.norm(v) for v in e]
    S = []
    V = list(range(len(r)))
    rank = literal_tie_rank(len(r), min(K, len(r)), layout)
    for _ in range(min(K, len(r))):
        def value(c):
            penalty = max((float(sim(np.dot(e[c], e[s]))) for s in S), default=0.0)
            return lam * r[c] - (1 - lam) * penalty
        best = max((c for c in V if c not in S), key=lambda c: (value(c), -rank[c]))
        S.append(best)
    return S


# Exact duplicates are left out here: MMR compares sums of floats, and two implementations may round a tie
# between identical views differently. DAGS only compares similarities with tau, so it keeps them.
@settings(max_examples=500, deadline=None)
@given(cases(noises=(0.01, 0.1, 1.0)), st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0]))
def test_mmr_equals_literal_equation(case, lam):
    scores, emb, k, _, _, layout = case
    got = mmr(scores, emb, k, lam, *(layout or (None, None)))
    assert list(got.indices) == literal_mmr(scores, emb, k, lam, layout)


@settings(max_examples=300, deadline=None)
@given(cases(noises=(0.01, 0.1, 1.0)), st.sampled_from([0.1, 0.5, 0.9]), st.floats(0.5, 4.0), st.floats(-6.0, 0.0))
def test_mmr_weighs_the_redundancy_map_of_the_cosine(case, lam, slope, intercept):
    """With a redundancy map, the penalty is the map of each cosine (lite's is a log1m Calibration; the map itself is
    tested against its formula in test_calibration.py, and rounds to float32, which the literal follows)."""
    scores, emb, k, _, _, layout = case
    redundancy = Calibration(slope, intercept, "log1m")
    got = mmr(scores, emb, k, lam, *(layout or (None, None)), redundancy=redundancy)
    assert list(got.indices) == literal_mmr(scores, emb, k, lam, layout, sim=lambda c: redundancy(np.array([c]))[0])


def test_run_selector_gives_mmr_the_map_unless_told_cosine():
    """`similarity` picks what MMR weighs; DAGS never sees the map."""
    rng = np.random.default_rng(3)
    views = [CandidateView(f, face) for f in range(4) for face in FACES]
    relevance, emb = rng.uniform(size=24), rng.normal(size=(24, 8))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    redundancy = Calibration(2.0, -5.0, "log1m")
    mapped = run_selector(SelectorConfig(name="mmr"), views, 5, relevance, emb, redundancy)
    cosine = run_selector(SelectorConfig(name="mmr", similarity="cosine"), views, 5, relevance, emb, redundancy)
    frames, horizontal = view_layout(views)
    assert mapped == mmr(relevance, emb, 5, 0.5, frames, horizontal, redundancy=redundancy)
    assert cosine == mmr(relevance, emb, 5, 0.5, frames, horizontal) and mapped != cosine
    assert run_selector(SelectorConfig(name="dags"), views, 5, relevance, emb, redundancy) == \
        run_selector(SelectorConfig(name="dags"), views, 5, relevance, emb)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=1, max_size=40), st.integers(1, 50))
def test_top_k_and_uniform_against_numpy(scores, k):
    scores = np.round(np.array(scores), 1)  # many ties
    expected = np.argsort(-scores, kind="stable")[:k]
    assert list(top_k(scores, k).indices) == expected.tolist()
    assert list(uniform(len(scores), k).indices) == np.round(np.linspace(0, len(scores) - 1,
                                                                         min(k, len(scores)))).astype(int).tolist()


def test_inputs_are_validated():
    with pytest.raises(ValueError, match="finite"):
        dags([0.1, float("nan")], np.eye(2), 1)
    with pytest.raises(ValueError, match=r"\(2, D\)"):
        dags([0.1, 0.2], np.eye(3), 1)
    with pytest.raises(ValueError, match="k must be"):
        top_k([0.1], 0)
    with pytest.raises(ValueError, match="is zero"):
        mmr([0.1, 0.2], np.array([[1.0, 0], [0, 0]]), 1)
    # unnormalised embeddings are normalised: scaling a row changes nothing
    emb = np.random.default_rng(0).normal(size=(6, 4))
    s = np.linspace(1, 0, 6)
    assert dags(s, emb, 3, 0.1, 0.5) == dags(s, emb * 7.0, 3, 0.1, 0.5)


def _views(t, faces=FACES):
    return [CandidateView(f, face) for f in range(t) for face in faces]


def test_dags_uniform_fallback_samples_moments_in_time_with_horizontal_faces():
    views = _views(20)  # T=20 frames, 6T = 120 cube faces
    config = SelectorConfig(name="dags", gamma=0.5)
    sel = run_selector(config, views, 5, relevance=np.zeros(120), embeddings=np.eye(120))
    picked = [views[i] for i in sel.indices]
    assert sel.fallback == "uniform-temporal"
    assert [v.frame for v in picked] == [0, 5, 10, 14, 19]
    assert [v.face for v in picked] == ["front", "right", "back", "left", "front"]
    old = run_selector(config.model_copy(update={"uniform": "index"}), views, 5, np.zeros(120), np.eye(120))
    assert old.indices == (0, 30, 60, 89, 119) and old.fallback == "uniform-index"  # frames 0, 5, 10 front; 14, 19 bottom
    assert [views[i].face for i in old.indices] == ["front", "front", "front", "bottom", "bottom"]


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 30), st.integers(1, 200))
def test_uniform_temporal_properties(t, k):
    views = _views(t)
    frames, horizontal = view_layout(views)
    sel = uniform(len(views), k, frames, horizontal)
    picked = [views[i] for i in sel.indices]
    k = min(k, len(views))
    assert len(set(sel.indices)) == len(sel.indices) == k
    assert sel.indices == tuple(literal_uniform_temporal(frames, horizontal, k))
    assert [v.frame for v in picked] == sorted(v.frame for v in picked)  # in time order
    horizontal_picked = sum(v.face in FACES[:4] for v in picked)
    assert horizontal_picked == min(k, 4 * t), "floor and ceiling faces only once every horizontal one is taken"
    if k <= t:
        assert len({v.frame for v in picked}) == k  # k distinct moments
        assert [v.frame for v in picked] == np.round(np.linspace(0, t - 1, k)).astype(int).tolist()
    counts = np.bincount([v.frame for v in picked], minlength=t)
    assert counts.max() - counts.min() <= (1 if k <= 4 * t else 2)  # every moment as often as it fits


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 40), st.integers(1, 50))
def test_whole_frames_keep_the_linspace_spread(n, k):
    views = [CandidateView(i) for i in range(n)]
    expected = np.round(np.linspace(0, n - 1, min(k, n))).astype(int).tolist()
    assert list(run_selector(SelectorConfig(name="uniform"), views, k).indices) == expected
    assert list(uniform(n, k).indices) == expected


@pytest.mark.parametrize("name", ["top_k", "mmr", "dags"])
def test_degenerate_scores_pick_horizontal_views_spread_in_time(name):
    views = _views(20)
    n = len(views)
    same = np.tile([1.0, 0.0], (n, 1))  # every view looks the same: MMR and DAGS have only ties to go on
    config = SelectorConfig(name=name, gamma=0.5, tau=1.0)  # identical views: tau turns them away, relaxed takes them
    for emb in (same, np.eye(n)):
        sel = run_selector(config, views, 5, relevance=np.full(n, 0.7), embeddings=emb)
        picked = [views[i] for i in sel.indices]
        assert sorted(v.frame for v in picked) == [0, 5, 10, 14, 19], (name, picked)
        assert all(v.face in FACES[:4] for v in picked)
    literal = run_selector(config.model_copy(update={"uniform": "index"}), views, 5, np.full(n, 0.7), np.eye(n))
    assert literal.indices == (0, 1, 2, 3, 4), "the index option breaks ties by index, top face included"


def test_layout_is_validated():
    with pytest.raises(ValueError, match="pass both or neither"):
        uniform(6, 2, frames=np.zeros(6))
    with pytest.raises(ValueError, match=r"must be \(6,\)"):
        top_k(np.zeros(6), 2, np.zeros(5), np.ones(5, dtype=bool))
    with pytest.raises(ValueError, match="bool array"):
        dags(np.zeros(6), np.eye(6), 2, 0.1, 0.97, np.zeros(6), np.ones(6))


def test_a_read_only_embedding_array_is_checked_once_and_selects_as_a_fresh_copy():
    """The checked float64 form of a read-only array is reused for it alone: a writable copy, another array of
    the same values, or one written in place is checked again, and every path selects the same."""
    from omnieqa import selection

    rng = np.random.default_rng(3)
    emb = rng.normal(size=(40, 8)).astype(np.float32)
    scores = rng.uniform(size=40)
    emb.setflags(write=False)
    first = dags(scores, emb, 5, 0.2, 0.9)
    kept = selection._last_checked[1]
    assert selection._last_checked[0]() is emb and dags(scores, emb, 5, 0.2, 0.9) == first
    assert selection._last_checked[1] is kept, "the same read-only array: its checked form reused"
    writable = emb.copy()
    assert dags(scores, writable, 5, 0.2, 0.9) == first and selection._last_checked[0]() is emb
    writable[:] = rng.normal(size=(40, 8))
    assert dags(scores, writable, 5, 0.2, 0.9) == dags(scores, writable.copy(), 5, 0.2, 0.9)
    with pytest.raises(ValueError, match="must be \\(39, D\\) for 39 scores"):
        dags(scores[:39], emb, 5, 0.2, 0.9)


def test_the_kept_checked_form_goes_with_its_array():
    """The checked float64 copy of the last read-only array (120 MB for 20k BLIP-2 views) is let go with the
    array, not kept until another array is checked."""
    import weakref

    from omnieqa import selection

    emb = np.random.default_rng(4).normal(size=(30, 8)).astype(np.float32)
    emb.setflags(write=False)
    dags(np.linspace(0, 1, 30), emb, 3, 0.2, 0.9)
    kept = weakref.ref(selection._last_checked[1])
    del emb
    assert selection._last_checked is None and kept() is None
