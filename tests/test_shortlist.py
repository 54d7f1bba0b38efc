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


def _pipeline(tiny_blip2, cache, variant=""):
    from omnieqa.config import load_method
    from omnieqa.pipeline import Pipeline

    return Pipeline(load_method(f"ours:model=blip2:local:{tiny_blip2},face_size=32{variant}"), device="cpu",
                    cache_dir=cache, show_progress=False)


def _without_timing(result) -> dict:
    """What was chosen and every candidate's scores (not the method's name, config or timings)."""
    out = result.to_json(candidates=True)
    return {key: out[key] for key in ("selected", "candidates", "fallback", "explanation")}


def test_the_method_option_shortlist_selects_as_no_shortlist_when_it_holds_every_view(tiny_blip2, sample_episode_dir,
                                                                                      tmp_path):
    from omnieqa.episode import load_episode

    episode = load_episode(sample_episode_dir)
    full = _pipeline(tiny_blip2, tmp_path).select(episode, QUESTIONS[0])
    n = len(full.views)
    for variant in (f",shortlist={n}", f",shortlist={n + 100}"):
        assert _without_timing(_pipeline(tiny_blip2, tmp_path, variant).select(episode, QUESTIONS[0])) == \
            _without_timing(full)


def test_a_shortlist_selects_among_the_itc_best_and_its_json_is_strict(tiny_blip2, sample_episode_dir, tmp_path):
    import json

    from omnieqa.episode import load_episode
    from omnieqa.pipeline import SelectionResult

    episode = load_episode(sample_episode_dir)
    pipeline = _pipeline(tiny_blip2, tmp_path, ",shortlist=8")
    result: SelectionResult = pipeline.select(episode, QUESTIONS[1])
    memory = pipeline.memory(episode)
    similarity = memory.model.itc(memory.scoring_features(), [QUESTIONS[1]])[0]
    inside = set(np.lexsort((np.arange(similarity.size), -similarity))[:8].tolist())
    assert set(result.selection.indices) <= inside and len(result.selection.indices) == 5
    rows = json.loads(json.dumps(result.to_json(candidates=True), allow_nan=False))["candidates"]
    assert sum(r["score"] is None for r in rows) == len(rows) - 8  # no ITM score outside the shortlist
    assert result.config["method"]["shortlist"] == 8  # the output says how it was made


def test_a_shortlist_is_refused_for_a_model_without_two_stages():
    from omnieqa.config import PresetError, load_method

    assert load_method("ours:shortlist=256").shortlist == 256
    with pytest.raises(PresetError, match="shortlist 4: only a blip2 model ranks by ITC before ITM, not lite"):
        load_method("ours:model=lite,shortlist=4")
    with pytest.raises(PresetError, match="shortlist"):
        load_method("ours:shortlist=0")


def test_a_memory_keeps_the_itc_features_so_a_shortlist_runs_no_image_pass(tiny_blip2, sample_episode_dir, tmp_path,
                                                                             monkeypatch):
    """ITC features are stored in the frame files (with --keep embeddings too): questions never run the
    image-only Q-Former pass that made them."""
    import omnieqa.models.blip2 as blip2
    from omnieqa.episode import load_episode
    from omnieqa.memory import build_memory

    memory = _pipeline(tiny_blip2, tmp_path).memory(load_episode(sample_episode_dir))
    passes = []
    real = blip2.query_outputs
    monkeypatch.setattr(blip2, "query_outputs", lambda m, v: passes.append(v.shape[0]) or real(m, v))
    first = memory.score(QUESTIONS, shortlist=6)
    assert passes == [] and memory.features()["itc"].shape[0] == len(memory.views)
    lean = build_memory(memory.episode, memory.model, tmp_path / "lean", keep="embeddings", show_progress=False,
                        settings=memory.settings)
    assert set(lean.features()) == {"embedding", "itc"}
    assert np.array_equal(lean.features()["itc"], memory.features()["itc"])
    assert np.array_equal(lean.score(QUESTIONS, shortlist=6).probability, first.probability)
