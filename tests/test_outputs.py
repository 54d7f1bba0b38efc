"""What `select` takes and what it writes: one method-spec parser for every `--method`, thresholds checked where
the configuration is built, the resolved configuration in every output, a report that explains each choice, and
the wording of counts and times."""

from __future__ import annotations

import json
import math
from html.parser import HTMLParser
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.cli.ingest import _ingest_lines
from omnieqa.config import PresetError, SelectorConfig, load_method
from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.models.base import description_key
from omnieqa.pipeline import Pipeline, SelectionResult
from omnieqa.report import score_distribution_figure, write_selection_report
from omnieqa.selection import dags, earlier_similarity
from omnieqa.layouts import ViewSpec
from omnieqa.views import CandidateView, candidate_views, view_layout

from test_select_cli import QUESTION, base_args  # noqa: F401 (the select tests' question and arguments, a fixture)

runner = CliRunner()


def _select_json(args) -> dict:
    result = runner.invoke(app, ["select", *args, "--json", "--scores"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


@pytest.mark.parametrize("spec", ["ours:uniform=index", "mmr:similarity=cosine"])
def test_select_takes_the_method_specs_eval_run_takes(spec, base_args, sample_episode_dir, tiny_blip2, tmp_path):
    """The variants the README and docs/design.md name run in `select`, as the same configuration `eval run` builds
    from them (both call `load_method`), and choose what a pipeline of that configuration chooses."""
    data = _select_json([*base_args, "--method", spec])
    model = f"blip2:local:{tiny_blip2}"
    expected = load_method(spec).override(model=model, face_size=64)
    assert data["method"] == spec and data["config"]["method"] == expected.model_dump(mode="json")
    assert (expected.selector.uniform, expected.selector.similarity) == \
        (("index", "redundancy") if "uniform" in spec else ("temporal", "cosine"))
    with pytest.warns(UserWarning, match="no adapter"):  # as select warned
        pipeline = Pipeline(expected, model=load_model(model, device="cpu"), cache_dir=tmp_path / "cache",
                            show_progress=False)
    direct = pipeline.select(load_episode(sample_episode_dir), QUESTION)
    assert [r["view"] for r in data["selected"]] == [v.id for v in direct.selected]


def test_a_bad_variant_is_one_line_exit_2(base_args, tmp_path):
    for spec, message in [("ours:foo=1", "method 'ours:foo=1': unknown setting 'foo'; the settings are "),
                          ("ours:tau", "expected name=value after ':'"),
                          ("nope:tau=0.9", "unknown method 'nope'")]:
        result = runner.invoke(app, ["select", *base_args, "--method", spec, "--out", str(tmp_path / "out")])
        assert result.exit_code == 2, result.output
        assert result.output.startswith("error: ") and message in result.output, result.output
        assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


@pytest.mark.parametrize("option, message", [
    (["--gamma", "2"], "gamma 2: must be in [0, 1], a match probability"),
    (["--gamma", "-1"], "gamma -1: must be in [0, 1], a match probability"),
    (["--gamma", "nan"], "gamma nan: must be in [0, 1]"),
    (["--tau", "5"], "tau 5.0: must be in [-1, 1]"),
    (["--tau", "-1.5"], "tau -1.5: must be in [-1, 1]"),
    (["-k", "0"], "k 0: must be >= 1"),
    (["--method", "mmr:lam=1.5"], "lam 1.5: must be in [0, 1]"),
    (["--method", "ours:threshold_on=score,gamma=1e999"], "gamma inf: must be a finite number"),
    (["--method", 'ours-refine:refine={"merge_deg": 200}'], "merge_deg 200: must be in (0, 180)"),
    (["--method", 'ours:refine={"min_gain": -0.5}'], "min_gain -0.5: must be >= 0"),
])
def test_out_of_range_settings_are_refused_before_anything_runs(option, message, base_args, tmp_path):
    """Each is one line naming the setting and its range, exit 2, with no memory built and no report written
    (`--gamma 2` used to run DAGS's uniform fallback and exit 0)."""
    result = runner.invoke(app, ["select", *base_args, *option, "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: method ") and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()


@settings(max_examples=200, deadline=None)
@given(st.floats(allow_nan=True, allow_infinity=True), st.floats(allow_nan=True, allow_infinity=True),
       st.sampled_from(["probability", "score"]))
def test_selector_ranges(gamma, tau, threshold_on):
    """gamma is a probability in [0, 1] on the probability, any finite number on a raw score (whose scale is the
    model's); tau is a cosine, in [-1, 1]. Presets, variants, the CLI and the service build through this."""
    valid = (0.0 <= gamma <= 1.0 if threshold_on == "probability" else math.isfinite(gamma)) and -1.0 <= tau <= 1.0
    try:
        config = load_method("ours").override(gamma=gamma, tau=tau, threshold_on=threshold_on)
    except PresetError as exc:
        assert not valid and len(str(exc).splitlines()) == 1
        assert f"{'tau' if not -1.0 <= tau <= 1.0 else 'gamma'} " in str(exc)  # the field checks come first
    else:
        assert valid and (config.selector.gamma, config.selector.tau) == (gamma, tau)


def test_selection_json_records_the_resolved_configuration(base_args, sample_episode_dir, tiny_blip2, tmp_path):
    out = tmp_path / "report"
    result = runner.invoke(app, ["select", *base_args, "--out", str(out), "--gamma", "0.2"])
    assert result.exit_code == 0, result.output
    config = json.loads((out / "selection.json").read_text())["config"]
    model_spec = f"blip2:local:{tiny_blip2}"
    method = load_method("ours").override(model=model_spec, face_size=64, gamma=0.2)
    assert config["method"] == method.model_dump(mode="json")  # the config object's own serialisation
    assert SelectorConfig.model_validate(config["method"]["selector"]) == method.selector
    model = load_model(model_spec, device="cpu")
    memory = build_memory(load_episode(sample_episode_dir), model, tmp_path / "cache",
                          ProjectionSettings(face_size=64), show_progress=False)
    assert config["model"] == {"spec": model.spec, "description": model.describe(),
                               "description_key": description_key(model.describe()), "memory_key": memory.key}
    assert config["keep"] == "all"
    page = (out / "report.html").read_text()
    assert "<th>gamma</th><td>0.2 (on the match probability)</td>" in page
    assert "<th>tau</th><td>0.97 (cosine similarity)</td>" in page
    # the default face size is resolved (a quarter of the 1024-px frames), and every option shows
    again = _select_json([*base_args[:6], "--tau", "0.5", "--interpolation", "bicubic", "-k", "3", "-q"])
    changed = {**config["method"], "face_size": 256, "interpolation": "bicubic", "k": 3,
               "selector": {**config["method"]["selector"], "gamma": 0.1, "tau": 0.5}}
    assert again["config"]["method"] == changed and again["config"]["model"]["memory_key"] != memory.key
    frames = _select_json([str(sample_episode_dir), QUESTION, "--method", "multi-frame", "-k", "2", "--cache",
                           str(tmp_path / "cache")])
    assert frames["config"] == {"method": load_method("multi-frame").override(k=2).model_dump(mode="json"),
                                "model": None, "keep": None}


class _Cards(HTMLParser):
    """Each report card's view id and the text of its classed spans: {view: {class: text}}."""

    def __init__(self):
        super().__init__()
        self.cards: dict[str, dict[str, str]] = {}
        self._card = self._span = None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "div" and attrs.get("class") == "card":
            self._card = self.cards.setdefault(attrs["data-view"], {})
        elif tag == "span" and self._card is not None:
            self._span = attrs.get("class")

    def handle_endtag(self, tag):
        if tag == "span":
            self._span = None

    def handle_data(self, data):
        if self._span:
            self._card[self._span] = data


def _literal_walk(relevance, emb, k, gamma, tau):
    """The first loop of Algorithm 1, as the paper writes it: (S, [(rejected, the member of S it is most like)])."""
    chosen, rejected = [], []
    for i in sorted(np.flatnonzero(relevance >= gamma), key=lambda i: -relevance[i]):
        sims = [float(emb[i] @ emb[s]) for s in chosen]
        if not chosen or max(sims) < tau:
            chosen.append(int(i))
        else:
            rejected.append((int(i), chosen[int(np.argmax(sims))]))
        if len(chosen) == k:
            break
    return chosen, rejected


def _synthetic_result(episode, config_spec: str, cache):
    """A DAGS result over the episode's 30 cube faces with relevance and embeddings made so that tau acts: the
    views come in near-duplicate pairs of alike relevance. (result, relevance (N,), embeddings (N, 16))."""
    views = candidate_views(episode)
    n = len(views)
    rng = np.random.default_rng(4)
    relevance = rng.uniform(0, 0.99, n // 2).repeat(2) + rng.uniform(0, 0.01, n)
    emb = rng.normal(size=(n // 2, 16)).repeat(2, axis=0) + 0.05 * rng.normal(size=(n, 16))
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    config = Pipeline(load_method(config_spec), cache_dir=cache).resolved_config(episode)
    selector = config["method"]["selector"]
    selection = dags(relevance, emb, config["method"]["k"], selector["gamma"], selector["tau"], *view_layout(views))
    result = SelectionResult(QUESTION, config["method"]["name"], config["method"]["k"], selection, views,
                             score=np.log(relevance), probability=relevance, relevance=relevance,
                             relevance_on="probability", config=config,
                             similarity=earlier_similarity(emb, selection.indices))
    return result, relevance, emb


def test_report_explains_each_choice(sample_episode_dir, tmp_path):
    """The numbers on each card equal those computed from the candidates: the relevance and whether it passed
    gamma, the largest cosine to the views chosen before it, and how many candidates tau turned away as too like
    it (a literal walk of Algorithm 1); the header shows gamma, tau and the total turned away."""
    episode = load_episode(sample_episode_dir)
    k, gamma, tau = 5, 0.3, 0.9
    result, relevance, emb = _synthetic_result(episode, f"ours:gamma={gamma},tau={tau},model=lite", tmp_path / "c")
    views, selection = result.views, result.selection
    page = write_selection_report(tmp_path, episode, result, [np.zeros((8, 8, 3), np.uint8)] * k).read_text()
    chosen, rejected = _literal_walk(relevance, emb, k, gamma, tau)
    assert selection.fallback is None and list(selection.indices) == chosen and rejected, "tau must act here"
    parser = _Cards()
    parser.feed(page)
    assert list(parser.cards) == [views[i].id for i in chosen]
    for j, (i, card) in enumerate(zip(chosen, parser.cards.values())):
        assert card["probability"] == f"probability {relevance[i]:.4f}" and card["relevance"] == f"{relevance[i]:.4f}"
        assert card["gamma-verdict"] == "passed gamma"
        if j:
            assert card["max-cosine"] == f"{max(emb[i] @ emb[c] for c in chosen[:j]):.4f}"
        assert card["rejected-by-tau"] == str(sum(like == i for _, like in rejected))
    assert f"<th>rejected by tau</th><td>{len(rejected)} candidates</td>" in page
    assert "<th>gamma</th><td>0.3 (on the match probability)</td>" in page and "<th>tau</th><td>0.9 (cosine" in page
    explained = json.loads((tmp_path / "selection.json").read_text())["explanation"]
    assert [(r["view"], r["like"]) for r in explained["rejected_by_tau"]] == \
        [(views[r].id, views[c].id) for r, c in rejected]
    assert "grid-template-columns: repeat(auto-fill" in page and "width: 420px" not in page  # cards fill the page


def test_refined_cards_explain_the_view_they_came_from(sample_episode_dir, tmp_path):
    """A refined view's card explains the candidate it was refined from; a view that took a slot freed by a merge
    says so instead of borrowing another view's reasons."""
    from omnieqa.pipeline import RefinedViews

    episode = load_episode(sample_episode_dir)
    result, relevance, _ = _synthetic_result(episode, "ours-refine:model=lite,k=3", tmp_path / "c")
    chosen = [result.views[i] for i in result.selection.indices]
    refill = next(v for v in result.views if v not in chosen)
    origins = (chosen[0], chosen[1], refill)
    moved = tuple(CandidateView.looking(v.frame, ViewSpec((v.spec.yaw_deg + 195 + 10 * j) % 360 - 180, 0.0, 120.0))
                  for j, v in enumerate(origins))  # turned apart, so no two share a name
    result.refined = RefinedViews(moved, np.ones(3), np.full(3, 0.5), 2, 9, origins)
    page = write_selection_report(tmp_path, episode, result, [np.zeros((8, 8, 3), np.uint8)] * 3).read_text()
    parser = _Cards()
    parser.feed(page)
    cards = [parser.cards[v.id] for v in moved]
    assert cards[1]["relevance"] == f"{relevance[result.selection.indices[1]]:.4f}"
    assert cards[0]["probability"] == "probability 0.5000"  # the refined view's own numbers
    assert "relevance" not in cards[2] and "took a slot that refinement freed by merging" in page
    assert "<th>tau</th><td>0.97 (cosine similarity)</td>" in page and "<th>refinement</th>" in page


def test_histogram_legend_leaves_the_rank_markers_visible():
    """The most relevant candidates, the chosen ones, sit at the right: a legend inside the axes' upper right
    covered their markers and rank numbers."""
    relevance = np.concatenate([np.linspace(0.0, 0.3, 60), [0.99, 0.97, 0.95, 0.93, 0.9]])
    chosen = list(range(60, 65))
    fig = score_distribution_figure(relevance, chosen, "match probability", 0.1)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # lays the figure out as savefig does
    renderer = canvas.get_renderer()
    ax = fig.axes[0]
    legends = [legend for legend in [ax.get_legend(), *fig.legends] if legend is not None]
    assert len(legends) == 1
    box = legends[0].get_window_extent(renderer)
    marks = [line for line in ax.lines if line.get_marker() == "v" and len(line.get_xdata())]
    assert len(marks) == len(chosen) and len(ax.texts) == len(chosen)
    for artist in [*marks, *ax.texts]:
        assert not box.overlaps(artist.get_window_extent(renderer)), artist


def test_counts_and_times_say_what_they_are(tmp_path):
    single = tmp_path / "one"
    single.mkdir()
    from conftest import SAMPLE_EPISODE

    (single / "a.jpg").write_bytes((SAMPLE_EPISODE / "01_bedroom.jpg").read_bytes())
    result = runner.invoke(app, ["select", str(single), "q?", "--method", "multi-frame", "-k", "2", "--cache",
                                 str(tmp_path / "cache")])
    assert result.exit_code == 2 and "has only 1 candidate view; use -k 1 or less" in result.output, result.output
    ingested = runner.invoke(app, ["ingest", str(single), "--out", str(tmp_path / "ingest"), "--face-size", "32",
                                   "-q"])
    assert ingested.exit_code == 0, ingested.output
    assert "one: 1 frame -> 6 views of 32px; projection and contact sheet in " in ingested.output
    report = SimpleNamespace(frames=5, seconds=29.85, frames_per_second=5 / 29.85)
    episode = SimpleNamespace(episode="ep", frames=5, views=30, face_size=256, seconds=0.67, memory=None,
                              contact_sheet="sheet.png")
    assert _ingest_lines([episode], report, "local")[:2] == [
        "encoded 5 frames with the model in 29.85 s (0.2 frames/s, local engine)",
        "ep: 5 frames -> 30 views of 256px; projection and contact sheet in 0.67 s"]
    help_text = runner.invoke(app, ["select", "--help"], env={"COLUMNS": "200"}).output
    assert "lite: offline" in help_text and "recall" in help_text and "0.79" not in help_text


def test_the_service_builds_methods_as_select_does(tiny_blip2, tmp_path):
    """`serve --method` and each request's method, gamma and tau go through the same parser and checks (a
    refused value answers 422 with the message, as every OmniEQAError does)."""
    from omnieqa.service import ServeConfig, Service

    spec = f"blip2:local:{tiny_blip2}"
    service = Service(ServeConfig(model=spec, method="mmr:similarity=cosine", cache=tmp_path / "cache"),
                      model=load_model(spec, device="cpu"))
    assert service.default == load_method("mmr:similarity=cosine").override(model=spec)
    assert service.method_config("ours:uniform=index", k=2).selector.uniform == "index"
    with pytest.raises(PresetError, match=r"gamma 2: must be in \[0, 1\]"):
        service.method_config("ours", gamma=2.0)
    with pytest.raises(PresetError, match=r"tau 5.0: must be in \[-1, 1\]"):
        service.method_config("ours", tau=5.0)
