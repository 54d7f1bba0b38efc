"""BLIP-2's two-stage relevance: ITC against transformers' own forward, and the shortlist's ITM against the full."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from omnieqa.models.blip2 import Blip2Relevance

QUESTIONS = ["Where is the red sofa?", "how many chairs are in the kitchen", "Is the door open"]


@pytest.fixture(scope="module")
def model(tiny_blip2):
    return Blip2Relevance(str(tiny_blip2), device="cpu")


@pytest.fixture(scope="module")
def views():
    rng = np.random.default_rng(3)
    return [rng.integers(0, 256, (48, 48, 3), dtype=np.uint8) for _ in range(12)]


@pytest.fixture(scope="module")
def features(model, views):
    return model.encode(views)


def test_itc_equals_transformers_retrieval_without_the_itm_head(model, views, features):
    tokens = model.tokenize(QUESTIONS)
    with torch.no_grad():
        out = model.model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                          pixel_values=model.transform(views, model.device, model.dtype),
                          use_image_text_matching_head=False)
    reference = out.logits_per_image.T.numpy()  # (N, Q) there, (Q, N) here
    assert features["itc"].shape == (12, 32, model.model.config.image_text_hidden_size)
    np.testing.assert_allclose(model.itc(features, QUESTIONS), reference, atol=1e-5)
    # derived from the vision states when a memory did not keep them: the same
    without = {k: v for k, v in features.items() if k != "itc"}
    np.testing.assert_allclose(model.itc(without, QUESTIONS), reference, atol=1e-5)
    assert np.ptp(reference) > 1e-3, "the similarity must depend on the view"


@settings(max_examples=15, deadline=None)
@given(extra=st.integers(0, 30))
def test_a_shortlist_of_every_view_is_the_full_itm_exactly(model, features, extra):
    full = model.score(features, QUESTIONS)
    short = model.score(features, QUESTIONS, shortlist=12 + extra)
    assert np.array_equal(full.score, short.score) and np.array_equal(full.probability, short.probability)


@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 11))
def test_a_shortlist_runs_itm_on_the_itc_best_and_ranks_them_first(model, features, n):
    full = model.score(features, QUESTIONS)
    short = model.score(features, QUESTIONS, shortlist=n)
    similarity = model.itc(features, QUESTIONS)
    for q in range(len(QUESTIONS)):
        # the reference shortlist: argsort of the similarity, ties by the lower index
        inside = np.sort(np.lexsort((np.arange(12), -similarity[q]))[:n])
        outside = np.setdiff1d(np.arange(12), inside)
        np.testing.assert_allclose(short.score[q, inside], full.score[q, inside], atol=1e-5)
        np.testing.assert_allclose(short.probability[q, inside], full.probability[q, inside], atol=1e-5)
        assert np.all(short.probability[q, outside] == 0) and np.all(short.score[q, outside] == -np.inf)
        assert short.probability[q, inside].min() > 0  # never tied with, so never below, a view outside


def test_itm_runs_only_on_the_shortlist(model, features, monkeypatch):
    import omnieqa.models.blip2 as blip2

    seen = []
    real = blip2.itm_logits
    monkeypatch.setattr(blip2, "itm_logits", lambda m, v, *a: seen.append(v.shape[0]) or real(m, v, *a))
    model.score(features, QUESTIONS[:2], shortlist=4)
    assert sum(seen) == 2 * 4
