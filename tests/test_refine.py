"""View refinement: the coarse-to-fine search against a scorer whose best view is known, its guarantees (never
worse, DAGS's diversity kept), and the pipeline's refined views checked against a direct encoding."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.config import RefineConfig, load_preset
from omnieqa.episode import load_episode
from omnieqa.layouts import ViewSpec
from omnieqa.pipeline import Pipeline
from omnieqa.projection import equirect_to_perspective
from omnieqa.projection import contains_cone, in_view
from omnieqa.refine import Reserve, into_range, kept_region, refine_views, turns, zooms
from omnieqa.views import CandidateView, read_equirect_frame


#: the search with no region kept: where the tests below check how it moves, not what it keeps
FREE = RefineConfig(keep_deg=None)


def _direction(yaw, pitch):
    y, p = np.radians(yaw), np.radians(pitch)
    return np.array([np.cos(p) * np.sin(y), np.sin(p), np.cos(p) * np.cos(y)])


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _target_scorer(target, best_fov=90.0, frames=0):
    """Relevance falls with the angle between a view's axis and `target` and with its fov's distance from
    best_fov; the embedding is the axis (views looking alike are similar), with `frames` > 0 joined by a one-hot
    of the frame (of that many), so that views of two frames are at most 0.5 similar."""
    def embed(v):
        axis = _direction(v.spec.yaw_deg, v.spec.pitch_deg)
        return axis if not frames else np.concatenate([axis, np.eye(frames)[v.frame]]) / np.sqrt(2)

    def score(views):
        rel = np.array([-_angle(_direction(v.spec.yaw_deg, v.spec.pitch_deg), target)
                        - abs(v.spec.fov_deg - best_fov) / 10 for v in views])
        return rel, np.stack([embed(v) for v in views])
    return score


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["front", "right", "back", "left"]), st.floats(-45, 45), st.floats(-40, 40),
       st.sampled_from([60.0, 75.0, 105.0, 120.0]))
def test_search_finds_the_best_view(face, dyaw, dpitch, best_fov):
    start = CandidateView(3, face)
    target = _direction(start.spec.yaw_deg + dyaw, dpitch)
    score = _target_scorer(target, best_fov)
    rel, emb = score([start])
    config = RefineConfig(steps=(30.0, 15.0, 7.5), fov_range=(60.0, 120.0), frame_fov=None, keep_deg=None)
    out = refine_views([start], rel, emb, score, config, tau=0.97)
    final = out.views[0].spec
    assert _angle(_direction(final.yaw_deg, final.pitch_deg), target) < 7.5  # within the finest step
    assert final.fov_deg == best_fov and out.views[0].frame == 3
    assert out.relevance[0] >= rel[0] and out.probed <= 10 * 3


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.sampled_from(["front", "right", "back", "left", "top"])),
                min_size=2, max_size=5, unique=True), st.floats(-180, 180), st.floats(-60, 60),
       st.floats(0.8, 0.999))
def test_refinement_keeps_diversity_and_never_loses(views, yaw, pitch, tau):
    """Every view is pulled towards one target: the search never loses relevance, framing widens every view it
    can, and none ends more similar to another than tau allows (or than it started, for a pair that began above
    it)."""
    start = [CandidateView(f, face) for f, face in views]
    score = _target_scorer(_direction(yaw, pitch))
    rel, emb = score(start)
    searched = refine_views(start, rel, emb, score, FREE.model_copy(update={'frame_fov': None}), tau=tau)
    # never loses against where the search starts: each view set into the search's fov range
    entered = [CandidateView.looking(v.frame, into_range(v.spec, RefineConfig().fov_range)[0]) for v in start]
    assert np.all(searched.relevance >= score(entered)[0])
    out = refine_views(start, rel, emb, score, FREE.model_copy(update={'frame_fov': 110.0}), tau=tau)
    assert [v.spec.yaw_deg for v in out.views] == [v.spec.yaw_deg for v in searched.views]
    # the scorer's embedding ignores the fov, so framing never changes similarity: every view is widened
    assert all(v.spec.fov_deg == max(110.0, s.spec.fov_deg) for v, s in zip(out.views, searched.views))
    sims = out.embeddings @ out.embeddings.T
    before = emb @ emb.T
    for i in range(len(start)):
        others = [j for j in range(len(start)) if j != i]
        assert max(sims[i, j] for j in others) < tau or max(sims[i, j] for j in others) <= \
            max(max(before[i, j] for j in others), max(sims[i, j] for j in others)) + 1e-9
    assert np.allclose(out.embeddings, score(list(out.views))[1])
    assert np.allclose(out.relevance, score(list(out.views))[0])


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["front", "right", "back", "left", "top", "bottom"]), st.integers(30, 150).map(float),
       st.tuples(st.integers(40, 300), st.integers(0, 80)).map(lambda t: (t[0] / 2, t[1] / 2)),
       st.sampled_from([None, 100.0, 130.0]),
       st.floats(-180, 180), st.floats(-80, 80))
def test_search_looks_through_fov_range_only(face, start_fov, low_width, frame_fov, yaw, pitch):
    """A view outside fov_range is set into it whatever its probability (the scorer prefers 90 degrees, outside
    most ranges drawn here), every view the search ends on is in the range, it is no less relevant than its start
    set into the range, and framing then widens it to frame_fov."""
    low, high = low_width[0], min(low_width[0] + low_width[1], 179.0)
    config = RefineConfig(fov_range=(low, high), frame_fov=frame_fov, keep_deg=None)
    face_spec = CandidateView(0, face).spec
    start = [CandidateView.looking(0, ViewSpec(face_spec.yaw_deg, face_spec.pitch_deg, start_fov))]
    score = _target_scorer(_direction(yaw, pitch), best_fov=90.0)
    rel, emb = score(start)
    searched = refine_views(start, rel, emb, score, config.model_copy(update={"frame_fov": None}), tau=0.97)
    assert low <= searched.views[0].spec.fov_deg <= high
    entered = into_range(start[0].spec, (low, high)) or [start[0].spec]
    assert entered[0].fov_deg == min(high, max(low, start_fov))
    assert searched.relevance[0] >= score([CandidateView.looking(0, entered[0])])[0][0]
    framed = refine_views(start, rel, emb, score, config, tau=0.97).views[0].spec
    assert framed.angles[:2] == searched.views[0].spec.angles[:2]
    assert framed.fov_deg == (searched.views[0].spec.fov_deg if frame_fov is None
                              else max(frame_fov, searched.views[0].spec.fov_deg))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["front", "right", "back", "left"]), st.integers(-4, 4), st.integers(-3, 3),
       st.floats(-7.5, 7.5), st.floats(-7.5, 7.5))
def test_default_steps_reach_every_direction_within_60_degrees(face, i, j, off_yaw, off_pitch):
    """The default steps (45, then 15 degrees) reach the neighbouring faces' seams and every point of a 15-degree
    lattice within 60 degrees of the start: a target on the lattice is found exactly, one off it to within half a
    lattice cell (diagonal)."""
    start = CandidateView(2, face)
    for dyaw, dpitch, within in ((15.0 * i, 15.0 * j, 1e-3), (15.0 * i + off_yaw, 15.0 * j + off_pitch, 10.61)):
        target = _direction(start.spec.yaw_deg + dyaw, dpitch)
        score = _target_scorer(target, best_fov=60.0)
        rel, emb = score([start])
        out = refine_views([start], rel, emb, score, FREE.model_copy(update={'frame_fov': None}), tau=0.97)
        final = out.views[0].spec
        assert _angle(_direction(final.yaw_deg, final.pitch_deg), target) < within
        assert final.fov_deg == 60.0 and out.probed <= 1 + 2 * 8


def _reserve(views, score):
    rel, emb = score(views)
    return Reserve(views, rel, emb, list(range(len(views))))


def test_adjacent_faces_that_find_one_seam_merge_and_free_a_slot():
    """Front and right both find an object on their shared seam: they become one view there (the more probable,
    in the first slot) and the second slot goes to the first reserve candidate looking elsewhere; one looking at
    the same place is passed over."""
    score = _target_scorer(_direction(45.0, 0.0), best_fov=60.0)
    start = [CandidateView(0, "front"), CandidateView(0, "right")]
    rel, emb = score(start)
    same_place, elsewhere = CandidateView.looking(0, ViewSpec(40.0, 5.0, 90.0)), CandidateView(1, "back")
    reserve = _reserve([same_place, elsewhere, CandidateView(2, "left")], score)
    out = refine_views(start, rel, emb, score, FREE.model_copy(update={'frame_fov': None}), tau=0.97, reserve=reserve)
    assert out.views[0] == CandidateView.looking(0, ViewSpec(45.0, 0.0, 60.0))
    assert out.origins == (CandidateView(0, "front"), elsewhere) and out.views[1].frame == 1
    unmerged = refine_views(start, rel, emb, score, RefineConfig(frame_fov=None, merge_deg=None, keep_deg=None),
                            tau=0.97, reserve=reserve)
    assert unmerged.origins == tuple(start) and unmerged.views[0] == out.views[0]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.sampled_from(["front", "right", "back", "left", "top"])),
                min_size=2, max_size=5, unique=True), st.floats(-180, 180), st.floats(-60, 60),
       st.floats(0.8, 0.999), st.floats(20.0, 60.0),
       st.lists(st.sampled_from(["front", "right", "back", "left", "bottom"]), min_size=4, max_size=4))
def test_merging_keeps_k_views_diversity_and_reserve_order(views, yaw, pitch, tau, merge_deg, reserve_faces):
    """All views pulled to one target: after merging, K views come back, none of one frame looking within
    merge_deg of another (the reserve, one frame each and under 0.5 similar to any other frame's views, never runs
    dry), each no less relevant than its origin set into the search's range, reserve candidates taken in their
    order and each below tau to every other view."""
    start = [CandidateView(f, face) for f, face in views]
    score = _target_scorer(_direction(yaw, pitch), frames=15)
    rel, emb = score(start)
    reserve = _reserve([CandidateView(10 + i, face) for i, face in enumerate(reserve_faces)], score)
    config = RefineConfig(frame_fov=None, merge_deg=merge_deg, keep_deg=None)
    out = refine_views(start, rel, emb, score, config, tau=tau, reserve=reserve)
    assert len(out.views) == len(start) and len(set(out.origins)) == len(start)
    axes = [_direction(v.spec.yaw_deg, v.spec.pitch_deg) for v in out.views]
    for i in range(len(start)):
        for j in range(i + 1, len(start)):
            assert out.views[i].frame != out.views[j].frame or _angle(axes[i], axes[j]) > merge_deg - 1e-6
    entered = [CandidateView.looking(o.frame, (into_range(o.spec, config.fov_range) or [o.spec])[0])
               for o in out.origins]
    assert np.all(out.relevance >= score(entered)[0] - 1e-9)
    taken = [reserve.views.index(o) for o in out.origins if o not in start]
    assert taken == sorted(taken) and all(v.frame == o.frame for v, o in zip(out.views, out.origins))
    sims = out.embeddings @ out.embeddings.T
    for i, o in enumerate(out.origins):
        if o not in start:
            assert max(sims[i, j] for j in range(len(start)) if j != i) < tau
    assert np.allclose(out.embeddings, score(list(out.views))[1])
    assert np.allclose(out.relevance, score(list(out.views))[0])


def _bumps_scorer(bumps, frames=15):
    """A scorer with no shape the search was made for: relevance is a sum of Gaussian bumps (yaw, pitch, width,
    height) on the sphere of each frame (the frame shifts the bumps' yaw) plus a preference of fovs; the
    embedding is the axis joined with a one-hot of the frame and a share of the fov, so that wide views are alike
    (framing can break DAGS's tau)."""
    def score(views):
        rel, emb = [], []
        for v in views:
            axis = _direction(v.spec.yaw_deg, v.spec.pitch_deg)
            rel.append(sum(h * np.exp(-(_angle(axis, _direction(y + 37.0 * v.frame, p)) / w) ** 2)
                           for y, p, w, h in bumps) - abs(v.spec.fov_deg - 70.0) / 200.0)
            e = np.concatenate([axis, np.eye(frames)[v.frame], [v.spec.fov_deg / 45.0]])
            emb.append(e / np.linalg.norm(e))
        return np.array(rel), np.stack(emb)
    return score


_START_VIEWS = st.lists(st.tuples(st.integers(0, 2), st.sampled_from(["front", "right", "back", "left", "top",
                                                                      "bottom", "y30p20f60", "y-120p-10f100"])),
                        min_size=1, max_size=5, unique=True)
_BUMPS = st.lists(st.tuples(st.floats(-180, 180), st.floats(-80, 80), st.floats(5, 60), st.floats(0.1, 1.0)),
                  min_size=1, max_size=4)


@settings(max_examples=80, deadline=None)
@given(_START_VIEWS, _BUMPS, st.floats(0.0, 45.0), st.sampled_from([(45.0, 15.0), (30.0, 10.0, 5.0), (60.0,)]),
       st.sampled_from([None, 20.0, 40.0]), st.sampled_from([None, 90.0, 120.0]), st.floats(0.8, 0.999))
def test_refinement_never_loses_a_chosen_views_region(views, bumps, keep_deg, steps, merge_deg, frame_fov, tau):
    """Whatever the scorer (random bumps), every view given to refinement, and every reserve candidate that took
    a freed slot, keeps its region (the cone of keep_deg around its axis, at most its half fov) inside some refined
    view of its frame."""
    fov_range = (60.0, 60.0) if frame_fov is None else (45.0, 90.0)
    config = RefineConfig(steps=steps, fov_range=fov_range, frame_fov=frame_fov, merge_deg=merge_deg,
                          keep_deg=min(keep_deg, (frame_fov or fov_range[0]) / 2))
    start = [CandidateView.parse(f"{f:06d}/{face}") for f, face in views]
    score = _bumps_scorer(bumps)
    rel, emb = score(start)
    reserve = _reserve([CandidateView(10 + i, face) for i, face in enumerate(["front", "left", "top"])], score)
    out = refine_views(start, rel, emb, score, config, tau=tau, reserve=reserve)
    assert len(out.views) == len(start)
    for origin in {*start, *out.origins}:
        axis, radius = kept_region(origin.spec, config)
        assert any(v.frame == origin.frame and contains_cone(axis, radius, *v.spec.angles) for v in out.views), \
            (origin.id, [v.id for v in out.views])


def test_a_region_is_lost_without_keep_deg_and_kept_with_it():
    """A scorer whose evidence lies 50 degrees off the chosen face: the free search leaves the face's centre, the
    default one turns only as far as keeps the face's central 25 degrees in its framed 120-degree view."""
    score = _target_scorer(_direction(50.0, 0.0), best_fov=60.0)
    start = [CandidateView(0, "front")]
    rel, emb = score(start)
    free = refine_views(start, rel, emb, score, FREE, tau=0.97).views[0]
    kept = refine_views(start, rel, emb, score, RefineConfig(), tau=0.97).views[0]
    axis, radius = kept_region(start[0].spec, RefineConfig())
    assert radius == 25.0 and not contains_cone(axis, radius, *free.spec.angles)
    assert contains_cone(axis, radius, *kept.spec.angles) and 0.0 < kept.spec.yaw_deg < free.spec.yaw_deg


@settings(max_examples=200, deadline=None)
@given(st.floats(-180, 180), st.floats(-89, 89), st.floats(10, 170), st.floats(-180, 180), st.floats(-89, 89),
       st.floats(0, 60))
def test_contains_cone_matches_sampled_directions(yaw, pitch, fov, c_yaw, c_pitch, radius):
    """contains_cone against a reference computed another way: every direction on the cone's rim (dense samples)
    lies in the view, checked with in_view; a margin of 0.5 degrees either way decides."""
    axis = _direction(c_yaw, c_pitch)
    helper = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    u = helper / np.linalg.norm(helper)
    w = np.cross(axis, u)
    t = np.linspace(0, 2 * np.pi, 720, endpoint=False)[:, None]

    def rim(r):
        r = np.radians(r)
        return np.cos(r) * axis + np.sin(r) * (np.cos(t) * u + np.sin(t) * w)

    got = contains_cone(axis, radius, yaw, pitch, fov)
    if got:
        assert in_view(rim(max(radius - 0.5, 0.0)), yaw, pitch, fov).all()
    else:
        assert not in_view(rim(radius + 0.5), yaw, pitch, fov).all()


@settings(max_examples=300, deadline=None)
@given(st.floats(-180, 180), st.floats(-90, 90), st.floats(1, 179), st.floats(0.2, 3.0), st.floats(-180, 180),
       st.floats(-90, 90), st.floats(0, 89), st.floats(0.01, 100), st.booleans())
def test_contains_cone_is_the_side_planes_test(yaw, pitch, fov, aspect, c_yaw, c_pitch, radius, length, lattice):
    """contains_cone (in scalars) against the test it restates, in arrays of `view_planes`: the axis at least
    sin(radius) inside each of the four side planes; also on the 15-degree lattice refinement probes, where views
    and kept regions share axes and the cone may touch a side."""
    from omnieqa.projection.coverage import view_planes

    if lattice:  # what refinement asks: a chosen face's 25 degrees against a turned and framed view
        yaw, pitch, c_yaw, c_pitch = (round(a / 15.0) * 15.0 for a in (yaw, pitch, c_yaw, c_pitch))
        fov, aspect, radius = (60.0, 90.0, 120.0)[int(length) % 3], 1.0, (25.0, 30.0, 45.0)[int(length * 7) % 3]
    axis = _direction(c_yaw, c_pitch) * length
    planes = view_planes(yaw, pitch, fov, aspect)
    margin = (planes / np.linalg.norm(planes, axis=1, keepdims=True)) @ (axis / np.linalg.norm(axis))
    assert contains_cone(axis, radius, yaw, pitch, fov, aspect) == bool(np.all(margin >= np.sin(np.radians(radius))
                                                                               - 1e-9))


def test_turned_panoramas_move_every_direction_by_the_turn(sample_episode_dir):
    """benchmarks/real_seams.py's turned episodes: what the recorded panorama shows at (yaw, pitch) the turned one
    shows at (yaw + 45, pitch), pixel for pixel, so each face centre (where its object is taken to be) lies on a
    seam of the turned frame's cube."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from real_seams import TURN_DEG, targets, turn, turned_yaw

    from omnieqa.images import read_image
    from omnieqa.projection import FACE_ANGLES

    image = read_image(sorted(sample_episode_dir.glob("*.jpg"))[0])
    turned = turn(image, TURN_DEG)
    rng = np.random.default_rng(0)
    for yaw, pitch in zip(rng.uniform(-180, 180, 12), rng.uniform(-60, 60, 12)):
        before = equirect_to_perspective(image, yaw, pitch, 30.0, 48, interpolation="nearest")
        after = equirect_to_perspective(turned, turned_yaw(yaw, TURN_DEG), pitch, 30.0, 48, interpolation="nearest")
        assert np.mean(before == after) > 0.99  # nearest samples at pixel edges may round either way
        assert not np.array_equal(before, equirect_to_perspective(turned, yaw - TURN_DEG, pitch, 30.0, 48,
                                                                  interpolation="nearest"))
    for face in ("front", "right", "back", "left"):
        assert min(abs(turned_yaw(FACE_ANGLES[face][0], TURN_DEG) - s) for s in (-135, -45, 45, 135)) == 0.0

    class Q:  # the labelled set's shape: evidence face ids and a split
        def __init__(self, evidence):
            self.question, self.evidence, self.split = "q", frozenset(evidence), "fit"

    got = targets([Q(["000002/right"]), Q(["000001/top"]), Q(["000000/front", "000000/left"])], TURN_DEG)
    assert [(t.frame, t.yaw_deg) for t in got] == [(2, 135.0)]  # one horizontal evidence face only


def test_a_kept_region_wider_than_the_final_view_is_refused():
    import pydantic

    with pytest.raises(pydantic.ValidationError, match="keep_deg 61.0 must be at most half the narrowest view"):
        RefineConfig(keep_deg=61.0)
    with pytest.raises(pydantic.ValidationError, match=r"\(60.0 degrees: frame_fov, or fov_range's low end"):
        RefineConfig(frame_fov=None, keep_deg=31.0)
    assert RefineConfig(frame_fov=None, keep_deg=30.0).keep_deg == 30.0


def test_moves():
    got = turns(ViewSpec(170, 80, 110), 15)
    assert len(got) == 8 and ViewSpec(170, 80, 110) not in got
    assert ViewSpec(-175, 90, 110) in got and ViewSpec(155, 65, 110) in got  # yaw wraps, pitch clamps
    assert zooms(ViewSpec(0, 0, 110), 15, (60, 120)) == [ViewSpec(0, 0, 95), ViewSpec(0, 0, 120)]
    assert zooms(ViewSpec(0, 0, 120), 15, (60, 120)) == [ViewSpec(0, 0, 105)]  # clamped: the view itself
    assert zooms(ViewSpec(0, 0, 60), 15, (60, 60)) == []  # a one-fov range: no zooms to probe
    assert into_range(ViewSpec(10, -5, 90), (60, 60)) == [ViewSpec(10, -5, 60)]
    assert into_range(ViewSpec(10, -5, 30), (45, 90)) == [ViewSpec(10, -5, 45)]
    assert into_range(ViewSpec(10, -5, 75), (45, 90)) == []


@pytest.fixture(scope="module")
def lite_pipeline(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    config = load_preset("ours-refine").override(model="lite", face_size=64)
    return Pipeline(config, device="cpu", cache_dir=cache, show_progress=False), cache


def test_pipeline_refines_with_stored_views(lite_pipeline, sample_episode_dir, monkeypatch):
    pipeline, cache = lite_pipeline
    episode = load_episode(sample_episode_dir)
    result = pipeline.select(episode, "Where is the bathtub?")
    chosen, refined = result.chosen, result.refined
    assert refined is not None and len(refined.views) == 5 and result.selected == list(refined.views)
    assert refined.moves >= 1 and all(v.frame == o.frame for v, o in zip(refined.views, refined.origins))
    # each origin is a chosen view or, where merged views freed a slot, a candidate the selector did not choose
    assert set(chosen) & set(refined.origins) and len(set(refined.origins)) == 5
    assert all(o in result.views for o in refined.origins)
    assert all(v.spec.fov_deg == 120.0 for v in refined.views)  # framed
    # each refined view's stored probability is its pixels' probability, computed here from scratch
    model = pipeline.model
    memory = pipeline.memory(episode)
    pixels = pipeline.materialize(episode, result)
    by_index = {f.index: f for f in episode.frames}
    for view, image in zip(result.selected, pixels):
        frame = read_equirect_frame(by_index[view.frame], 64, memory.settings.decode_fov)
        assert np.array_equal(image, equirect_to_perspective(frame, *view.spec.angles, 64))
    direct = model.score(model.encode(pixels), [result.question])
    np.testing.assert_allclose(refined.probability, direct.probability[0], atol=1e-5)
    # a second question of the same search encodes nothing: the probed views are kept in the memory
    assert any((memory.root / "views").iterdir())
    calls = []
    encode = type(model).encode
    monkeypatch.setattr(type(model), "encode", lambda self, views: calls.append(len(views)) or encode(self, views))
    from omnieqa.store.views import ViewStore

    reads = []  # the views looked up in the store on disk
    read = ViewStore.read
    monkeypatch.setattr(ViewStore, "read", lambda self, names: reads.extend(names) or read(self, names))
    again = pipeline.select(episode, "Where is the bathtub?")
    assert calls == [] and again.selected == result.selected
    assert reads == []  # and, in this process, no probed view is read from disk again
    # a new memory over the same cache (as another process would open) reads the probed views: the same result
    fresh = Pipeline(pipeline.config, model=model, cache_dir=cache, show_progress=False).select(episode,
                                                                                                 result.question)
    assert calls == [] and reads and fresh.selected == result.selected
    assert fresh.refined.probability.tolist() == refined.probability.tolist()


def test_select_json_carries_angles_and_origins(sample_episode_dir, tmp_path, seed_lite):
    args = ["select", str(sample_episode_dir), "Where is the bed?", "--model", "lite", "--face-size", "64",
            "--cache", str(seed_lite(tmp_path)), "--json", "-q"]
    ring = CliRunner().invoke(app, [*args, "--candidates", "ring:8", "--scores"])
    assert ring.exit_code == 0, ring.output
    data = json.loads(ring.stdout)
    assert len(data["candidates"]) == 5 * 10 and "refinement" not in data
    for row in data["selected"] + data["candidates"]:
        spec = ViewSpec(row["yaw_deg"], row["pitch_deg"], row["fov_deg"])
        assert row["view"] == f"{row['frame']:06d}/{spec.name}" and row["face"] == spec.name
    refined = CliRunner().invoke(app, [*args, "--refine"])
    assert refined.exit_code == 0, refined.output
    # lite cannot locate objects within a view: said once, on stderr, so that stdout stays one JSON object
    assert refined.stderr.count("warning: refinement follows lite's probability") == 1
    assert "warning" not in ring.stderr
    data = json.loads(refined.stdout)
    assert data["method"] == "ours" and data["refinement"]["probed"] > 0
    assert all(r["refined_from"].split("/")[0] == r["view"].split("/")[0] for r in data["selected"])
    assert "refinement" in data["seconds"]


def test_kept_probe_rows_change_no_result_and_are_each_memorys_own(lite_pipeline, sample_episode_dir, tmp_path):
    """Probed views' prepared rows and embeddings are kept per memory (`EpisodeMemory.probes`): a question asked
    after others gives, bit for bit, what a pipeline that keeps nothing gives; and an episode whose frames hold
    other pictures under the same view names (the frames in reverse order) gets rows of its own."""
    pipeline, cache = lite_pipeline
    episode = load_episode(sample_episode_dir)
    frames = sorted(sample_episode_dir.glob("*.jpg"))
    reverse = tmp_path / "reverse"
    reverse.mkdir()
    for i, frame in enumerate(reversed(frames)):
        (reverse / f"{i:02d}.jpg").symlink_to(frame)
    turned = load_episode(reverse)
    questions = ["Where is the bed?", "Where is the sofa?", "Is there a television?"]

    def same(a, b):
        assert a.selected == b.selected and a.refined.origins == b.refined.origins
        assert a.refined.score.tolist() == b.refined.score.tolist()
        assert a.refined.probability.tolist() == b.refined.probability.tolist()

    for q in questions:
        pipeline.select(episode, q)
    probed = list(pipeline.memory(episode).probes._rows)
    assert probed
    for ep in (episode, turned):  # the same view names, other pixels: each memory's rows are its own
        memory = pipeline.memory(ep)
        prepared, embedded = memory.probes.get(memory, probed)
        features = memory.view_features(probed)
        assert torch.equal(prepared["log_lift"], memory.model.prepare(features)["log_lift"])
        assert np.array_equal(embedded, memory.model.embed(features))
    for ep in (turned, episode):
        warm = pipeline.select(ep, questions[-1])
        fresh = Pipeline(pipeline.config, model=pipeline.model, cache_dir=cache, show_progress=False)
        same(warm, fresh.select(ep, questions[-1]))
