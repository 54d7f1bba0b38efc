"""Selectors against literal implementations of the paper's Algorithm 1 and MMR equation, and hand cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.selection import dags, mmr, top_k, uniform


def literal_dags(s, e, K, gamma, tau):
    """Algorithm 1 written out step by step, with plain lists and loops."""
    N = len(s)
    K = min(K, N)
    e = [np.asarray(v) / np.linalg.norm(v) for v in e]

    def sim(a, b):
        return float(np.dot(e[a], e[b]))

    C_high = [i for i in range(N) if s[i] >= gamma]
    C_low = [i for i in range(N) if s[i] < gamma]
    if len(C_high) == 0:
        return [int(round_half_even(x)) for x in np.linspace(0, N - 1, K)], "uniform"
    C_high.sort(key=lambda i: (-s[i], i))
    S, R = [], []
    for c in C_high:
        if len(S) == 0 or max(sim(c, x) for x in S) < tau:
            S.append(c)
        else:
            R.append(c)
        if len(S) >= K:
            return S, None
    fallback = None
    for r in R:  # R is in score order already
        if len(S) >= K:
            break
        S.append(r)
        fallback = "relaxed"
    for c in sorted(C_low, key=lambda i: (-s[i], i)):
        if len(S) >= K:
            break
        if max(sim(c, x) for x in S) < tau:
            S.append(c)
            fallback = "low"
    if len(S) < K:
        for c in sorted(range(N), key=lambda i: (-s[i], i)):
            if len(S) >= K:
                break
            if c not in S:
                S.append(c)
                fallback = "fill"
    return S, fallback


def round_half_even(x):
    return np.round(x)


@st.composite
def cases(draw, noises=(0.0, 0.01, 0.1, 1.0)):
    n = draw(st.integers(1, 24))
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
    return scores, emb, k, gamma, tau


@settings(max_examples=3000, deadline=None)
@given(cases())
def test_dags_equals_literal_algorithm_1(case):
    scores, emb, k, gamma, tau = case
    got = dags(scores, emb, k, gamma, tau)
    expected, fallback = literal_dags(scores, emb, k, gamma, tau)
    assert list(got.indices) == expected
    assert got.fallback == fallback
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
    assert sel.indices == (0, 3, 6, 9) and sel.fallback == "uniform"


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


def literal_mmr(r, e, K, lam):
    e = [np.asarray(v) / np.linalg.norm(v) for v in e]
    S = []
    V = list(range(len(r)))
    for _ in range(min(K, len(r))):
        def value(c):
            penalty = max((float(np.dot(e[c], e[s])) for s in S), default=0.0)
            return lam * r[c] - (1 - lam) * penalty
        best = max((c for c in V if c not in S), key=lambda c: (value(c), -c))
        S.append(best)
    return S


# Exact duplicates are left out here: MMR compares sums of floats, and two implementations may round a tie
# between identical views differently. DAGS only compares similarities with tau, so it keeps them.
@settings(max_examples=500, deadline=None)
@given(cases(noises=(0.01, 0.1, 1.0)), st.sampled_from([0.0, 0.1, 0.5, 0.9, 1.0]))
def test_mmr_equals_literal_equation(case, lam):
    scores, emb, k, _, _ = case
    assert list(mmr(scores, emb, k, lam).indices) == literal_mmr(scores, emb, k, lam)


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
