"""The selection report over long recordings: past `SUMMARY_ABOVE` candidates its plots summarise per bin of
frames (bins checked against a loop), the chosen views are still drawn one by one, and report.html does not grow
with the candidates."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.config import load_method
from omnieqa.episode import load_episode
from omnieqa.episode_types import Episode, Frame
from omnieqa.pipeline import Pipeline, SelectionResult
from omnieqa.projection import FACES
from omnieqa.report import (MAX_GROUPS, SUMMARY_ABOVE, TIME_BINS, frame_bin_edges, rank_labels,
                            score_distribution_figure, time_bins, timeline_figure, write_selection_report)
from omnieqa.selection import dags, earlier_similarity
from omnieqa.views import CandidateView, view_layout

from test_select_cli import QUESTION

K = 5


def _loop_bins(frames, relevance, edges):
    """The reference: each bin's views found by testing every view against the bin's edges, one bin at a time."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = [r for f, r in zip(frames, relevance) if lo <= f < hi]
        rows.append((len(inside), max(inside) if inside else np.nan, np.median(inside) if inside else np.nan))
    return rows


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 400), st.floats(-5, 5, allow_nan=False)), min_size=1, max_size=300),
       st.integers(1, 60))
def test_time_bins_equal_a_loop(views, bins):
    """Per-bin count, max and median equal a loop over the bins; the bins are whole frames of equal width, at
    most `bins` of them, and cover every view exactly once; the max over all bins is the global max; empty bins
    (frames with gaps) are NaN."""
    frames, relevance = np.array([f for f, _ in views]), np.array([r for _, r in views])
    edges = frame_bin_edges(frames, bins)
    widths = np.diff(edges)
    assert len(edges) - 1 <= bins and (widths == widths[0]).all() and widths[0] >= 1
    assert edges[0] <= frames.min() and frames.max() < edges[-1]
    assert all(sum(lo <= f < hi for lo, hi in zip(edges[:-1], edges[1:])) == 1 for f in frames)
    got = time_bins(frames, relevance, edges)
    want = _loop_bins(frames, relevance, edges)
    np.testing.assert_array_equal(got.count, [c for c, _, _ in want])
    np.testing.assert_array_equal(got.max, [m for _, m, _ in want])  # NaN equals NaN here
    np.testing.assert_allclose(got.median, [m for _, _, m in want], rtol=0, atol=1e-12)
    assert got.count.sum() == len(frames) and np.nanmax(got.max) == relevance.max()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 50), min_size=1, max_size=80), st.sets(st.integers(1, 60), max_size=10))
def test_time_bins_on_any_edges(frames, inner):
    """Edges of unequal width with many empty bins: still the loop's answer."""
    frames = np.array(frames)
    relevance = np.random.default_rng(len(frames)).uniform(size=len(frames))
    edges = np.array(sorted({0, 61, *inner}))
    got = time_bins(frames, relevance, edges)
    want = _loop_bins(frames, relevance, edges)
    np.testing.assert_array_equal(got.count, [c for c, _, _ in want])
    np.testing.assert_array_equal(got.max, [m for _, m, _ in want])
    np.testing.assert_allclose(got.median, [m for _, _, m in want], rtol=0, atol=1e-12)


def _views(n: int) -> list[CandidateView]:
    return [CandidateView(f, face) for f in range(-(-n // 6)) for face in FACES][:n]


def _relevance(n: int) -> np.ndarray:
    return np.random.default_rng(n).beta(0.5, 3.0, n)


def _points(ax) -> int:
    return sum(len(line.get_xdata()) for line in ax.lines)


def test_a_long_timeline_summarises_per_bin():
    """20,000 views: a bounded number of drawn points (a step line per face group, the K rings, gamma's line), one
    band; each face's line is its max per bin as a loop computes it; the chosen views are ringed where they are."""
    n = 20_000
    views, relevance = _views(n), _relevance(n)
    chosen = [int(i) for i in np.argsort(-relevance)[:K]]
    ax = timeline_figure(views, relevance, chosen, "match probability", 0.3).axes[0]
    assert _points(ax) <= len(FACES) * (TIME_BINS + 1) + K + 2 and len(ax.collections) == 1
    rings = [line for line in ax.lines if line.get_markersize() == 11]
    assert [(float(line.get_xdata()[0]), float(line.get_ydata()[0])) for line in rings] == \
        [(views[i].frame, relevance[i]) for i in chosen]
    frames = np.array([v.frame for v in views])
    lines = {line.get_label(): line for line in ax.lines}
    for face in FACES:
        line = lines[f"{face}: max"]
        edges = line.get_xdata()
        mine = [(v.frame, r) for v, r in zip(views, relevance) if v.face == face]
        expected = [max(r for f, r in mine if lo <= f < hi) for lo, hi in zip(edges[:-1], edges[1:])]
        np.testing.assert_array_equal(line.get_ydata()[:-1], expected)
    assert edges[0] == 0 and edges[-1] > frames.max() and len(edges) - 1 <= TIME_BINS


def test_a_short_timeline_marks_every_view():
    """Up to `SUMMARY_ABOVE` views (2000, as the README says), one mark each, as before; one more summarises."""
    assert SUMMARY_ABOVE == 2000
    views, relevance = _views(SUMMARY_ABOVE + 1), _relevance(SUMMARY_ABOVE + 1)
    ax = timeline_figure(views[:-1], relevance[:-1], [0, 1], "match probability", None).axes[0]
    assert sum(len(line.get_xdata()) for line in ax.lines if line.get_markersize() == 3) == SUMMARY_ABOVE
    assert not ax.collections
    assert len(timeline_figure(views, relevance, [0, 1], "match probability", None).axes[0].collections) == 1


def test_a_long_histogram_keeps_its_marks_legible():
    """20,000 views: counts on a log scale, K markers, one label per rank (or per cluster of near-equal ranks), a
    legend of two entries; views without a score (outside a shortlist) are left out of the bars and counted."""
    n = 20_000
    relevance = _relevance(n)
    relevance[:100] = -np.inf
    chosen = [int(i) for i in np.argsort(-relevance)[:K]]
    fig = score_distribution_figure(relevance, chosen, "relevance score", 0.3)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and len(fig.legends[0].get_texts()) == 2
    assert len([line for line in ax.lines if line.get_marker() == "v" and len(line.get_xdata())]) == K
    labels = [t.get_text() for t in ax.texts]
    assert sorted(int(r) for text in labels for r in text.split(",")) == list(range(1, K + 1))
    assert "100 views without a score left out" in ax.get_xlabel()


def test_near_equal_ranks_share_a_label():
    assert rank_labels(np.array([0.5, 0.9, 0.5001, 0.95]), 0.01) == [(0.5, "1,3"), (0.9, "2"), (0.95, "4")]
    assert rank_labels(np.array([0.5, 0.5001]), 0.01, [2, 5]) == [(0.5, "2,5")]


def test_ranks_ringed_at_one_frame_and_relevance_share_a_timeline_label():
    """Views 1 and 3 of frame 2 at almost the same relevance were two numbers drawn over each other; the same
    relevance at another frame keeps its own label."""
    views = [CandidateView(f, face) for f in range(4) for face in FACES]
    relevance = np.linspace(0.0, 0.5, len(views))
    chosen = [13, 2, 14, 20]  # frame 2, frame 0, frame 2, frame 3
    relevance[14] = relevance[13] + 1e-4
    relevance[20] = relevance[13]
    ax = timeline_figure(views, relevance, chosen, "match probability", None).axes[0]
    labels = sorted((t.get_text(), t.xy[0]) for t in ax.texts)
    assert labels == [("1,3", 2), ("2", 0), ("4", 3)]
    assert len([line for line in ax.lines if line.get_markersize() == 11]) == len(chosen), "every view ringed"


def _long_result(sample_episode_dir, n: int, cache):
    """A DAGS result over n cube faces of a synthetic episode whose frames reuse the sample's files."""
    sample = load_episode(sample_episode_dir)
    frames = tuple(Frame(i, sample.frames[i % len(sample)].path) for i in range(-(-n // 6)))
    episode = Episode("long", sample.root, frames, sample.kind, sample.size)
    views, relevance = _views(n), _relevance(n)
    emb = np.random.default_rng(1).normal(size=(n, 16))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    config = Pipeline(load_method(f"ours:model=lite,k={K}"), cache_dir=cache).resolved_config(episode)
    selector = config["method"]["selector"]
    selection = dags(relevance, emb, K, selector["gamma"], selector["tau"], *view_layout(views))
    result = SelectionResult(QUESTION, config["method"]["name"], K, selection, views, score=np.log(relevance),
                             probability=relevance, relevance=relevance, relevance_on="probability",
                             config=config, similarity=earlier_similarity(emb, selection.indices))
    return episode, result


def test_the_report_of_20000_views_stays_the_size_of_a_short_ones(sample_episode_dir, tmp_path):
    """report.html holds the settings, the K cards and the plots, nothing per candidate: at 20,000 views it is
    the size of the report of 300 (the counts in its header aside); selection.json keeps every candidate, the
    record of their scores."""
    sizes = {}
    for n in (300, 20_000):
        episode, result = _long_result(sample_episode_dir, n, tmp_path / "cache")
        out = tmp_path / str(n)
        page = write_selection_report(out, episode, result, [np.zeros((8, 8, 3), np.uint8)] * K)
        sizes[n] = len(page.read_text())
        assert len(json.loads((out / "selection.json").read_text())["candidates"]) == n
    assert abs(sizes[20_000] - sizes[300]) < 64, sizes


def test_a_timeline_of_many_face_groups_keeps_its_axes():
    """`ring:126`: 126 face groups got a legend entry each, which squeezed the axes to nothing (matplotlib warned
    that constrained layout collapsed them). Past `MAX_GROUPS` groups all views share one mark and one entry; every
    view is still marked."""
    import warnings

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from omnieqa.layouts import parse_layout

    faces = parse_layout("ring:126").names
    views = [CandidateView(f, face) for f in range(5) for face in faces]
    relevance = _relevance(len(views))
    fig = timeline_figure(views, relevance, [0, 1, 2], "match probability", 0.3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the collapse was only a warning
        FigureCanvasAgg(fig).draw()
    ax = fig.axes[0]
    assert len(fig.legends[0].get_texts()) <= MAX_GROUPS + 1
    assert ax.get_window_extent().height > 0.5 * fig.bbox.height
    assert sum(len(line.get_xdata()) for line in ax.lines if line.get_markersize() == 3) == len(views)
