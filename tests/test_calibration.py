"""Calibrated match probabilities: the logistic map, its fit, the packaged table and CLIP's use of it."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.models.calibration import (ITM_PRIOR, Calibration, CalibrationError, calibration_for,
                                        packaged_calibrations, prior_weights)

finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(slope=st.floats(1e-3, 50), intercept=st.floats(-50, 50), transform=st.sampled_from(["log", "identity", "log1m"]),
       scores=st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=2, max_size=50))
def test_map_is_monotone_and_inside_0_1(slope, intercept, transform, scores):
    cal = Calibration(slope, intercept, transform)
    ordered = np.sort(np.asarray(scores))
    p = cal(ordered)
    assert p.dtype == np.float32 and np.all((p >= 0) & (p <= 1))
    assert np.all(np.diff(p) >= 0), "a higher score never gets a lower probability"


def test_map_is_the_logistic_of_its_formula():
    cal = Calibration(0.5, -1.0, "log", floor=1e-6)
    s = np.array([0.0, 1e-8, 1e-3, 0.5, 1.0])
    ref = 1 / (1 + np.exp(-(0.5 * np.log(np.maximum(s, 1e-6)) - 1.0)))
    np.testing.assert_allclose(cal(s), ref, rtol=1e-6)
    # log1m, for a cosine: p -> 1 as the cosine -> 1, and a cosine above 1 (rounding) stays at the floor's value
    cal = Calibration(2.0, -5.0, "log1m", floor=1e-6)
    c = np.array([-1.0, 0.0, 0.5, 0.99, 1.0, 1.0 + 1e-7])
    ref = 1 / (1 + np.exp(-(2.0 * -np.log(np.maximum(1 - c, 1e-6)) - 5.0)))
    np.testing.assert_allclose(cal(c), ref, rtol=1e-6)
    assert cal(np.array([1.0]))[0] > 0.99999


def test_fit_recovers_a_known_map_and_matches_the_prior():
    rng = np.random.default_rng(0)
    score = rng.uniform(-3, 3, 20000)
    label = rng.random(score.size) < 1 / (1 + np.exp(-(2.0 * score - 1.0)))
    plain = Calibration.fit(score, label, prior=None, l2=0.0)
    assert plain.slope == pytest.approx(2.0, rel=0.05) and plain.intercept == pytest.approx(-1.0, abs=0.08)
    # reweighted to BLIP-2's odds: the weighted mean probability is the prior (the intercept's score equation)
    reweighted = Calibration.fit(score, label, l2=0.0)
    w = prior_weights(label, ITM_PRIOR)
    assert np.average(reweighted(score), weights=w) == pytest.approx(ITM_PRIOR, abs=1e-4)
    base = label.mean()
    shift = np.log(ITM_PRIOR / (1 - ITM_PRIOR)) - np.log(base / (1 - base))
    assert reweighted.intercept - plain.intercept == pytest.approx(shift, abs=0.05)


def test_fit_refuses_what_it_cannot_calibrate():
    with pytest.raises(CalibrationError, match="both matching and non-matching"):
        Calibration.fit(np.arange(5.0), np.zeros(5, bool))
    with pytest.raises(CalibrationError, match="not increasing"):
        Calibration.fit(np.arange(10.0), np.arange(10) < 5)  # higher score, fewer matches
    with pytest.raises(CalibrationError, match="slope > 0"):
        Calibration(-1.0, 0.0)


def test_packaged_lite_maps_and_checkpoint_folder_files(tmp_path):
    lite = packaged_calibrations()["lite"]
    assert lite.transform == "log" and lite.slope > 0 and "fit split" in lite.fitted_on
    redundancy = packaged_calibrations("redundancy")["lite"]
    assert redundancy.transform == "log1m" and "pairs" in redundancy.fitted_on
    assert calibration_for("lite", what="redundancy") == redundancy
    assert calibration_for("clip:nowhere") is None and calibration_for("clip:nowhere", what="redundancy") is None
    for what, name in (("match", "omnieqa_calibration.json"), ("redundancy", "omnieqa_redundancy.json")):
        (tmp_path / name).write_text(json.dumps(Calibration(3.0, -1.0, "log1m" if what == "redundancy" else "identity").to_json()))
    assert calibration_for("clip:x", tmp_path) == Calibration(3.0, -1.0)
    assert calibration_for("clip:x", tmp_path, "redundancy") == Calibration(3.0, -1.0, "log1m")
    (tmp_path / "omnieqa_redundancy.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="omnieqa_redundancy.json"):
        calibration_for("clip:x", tmp_path, "redundancy")
    assert calibration_for("clip:x", tmp_path) == Calibration(3.0, -1.0)  # the match map is another file


def test_clip_probability_is_its_calibrated_cosine(tiny_clip, tmp_path):
    import shutil

    from omnieqa.models import load_model

    folder = tmp_path / "clip"
    shutil.copytree(tiny_clip, folder)
    rng = np.random.default_rng(1)
    views = [rng.integers(0, 256, (48, 48, 3), dtype=np.uint8) for _ in range(4)]
    plain = load_model(f"clip:local:{folder}", device="cpu")
    assert not plain.has_probability and plain.score(plain.encode(views), ["a bed"]).probability is None
    cal = Calibration(8.0, 0.5)
    (folder / "omnieqa_calibration.json").write_text(json.dumps(cal.to_json()))
    model = load_model(f"clip:local:{folder}", device="cpu")
    scores = model.score(model.encode(views), ["a bed", "a sofa"])
    assert model.has_probability and model.describe() != plain.describe()
    np.testing.assert_allclose(scores.probability, 1 / (1 + np.exp(-(8.0 * scores.score + 0.5))), rtol=1e-5)
    assert plain.redundancy is None and model.redundancy is None  # MMR weighs the cosine ...
    (folder / "omnieqa_redundancy.json").write_text(json.dumps(Calibration(2.0, -4.0, "log1m").to_json()))
    assert load_model(f"clip:local:{folder}", device="cpu").redundancy == Calibration(2.0, -4.0, "log1m")  # ... or its map
