"""`omnieqa select`: the JSON schema, agreement with `dags` over the printed scores, the report, and errors."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.config import PresetError, RefineConfig, load_preset, preset_names
from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.selection import dags
from omnieqa.projection import FACE_ANGLES
from omnieqa.views import view_layout

runner = CliRunner()
QUESTION = "Where is the red sofa?"


@pytest.fixture
def base_args(sample_episode_dir, tiny_blip2, tmp_path):
    return [str(sample_episode_dir), QUESTION, "--model", f"blip2:local:{tiny_blip2}", "--cache", str(tmp_path / "cache"),
            "--face-size", "64", "-q"]


def test_json_schema_and_dags_agreement(base_args, sample_episode_dir, tiny_blip2, tmp_path):
    result = runner.invoke(app, ["select", *base_args, "--json", "--scores", "--gamma", "0.5", "--tau", "0.9"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)  # exactly one JSON object, nothing else on stdout
    assert set(data) >= {"question", "method", "k", "fallback", "selected", "candidates"}
    assert data["question"] == QUESTION and data["method"] == "ours" and data["k"] == 5
    assert len(data["candidates"]) == 30 and [c["view"] for c in data["candidates"]][:2] == ["000000/front",
                                                                                          "000000/right"]
    for row in data["selected"] + data["candidates"]:
        assert set(row) == {"view", "frame", "face", "yaw_deg", "pitch_deg", "fov_deg", "score", "probability"}
        assert re.fullmatch(r"\d{6}/(front|right|back|left|top|bottom)", row["view"])
        assert (row["yaw_deg"], row["pitch_deg"], row["fov_deg"]) == (*FACE_ANGLES[row["face"]], 90.0)
        assert 0.0 <= row["probability"] <= 1.0
    episode = load_episode(sample_episode_dir)
    model = load_model(f"blip2:local:{tiny_blip2}", device="cpu")
    memory = build_memory(episode, model, tmp_path / "cache", ProjectionSettings(face_size=64), show_progress=False)
    probabilities = np.array([c["probability"] for c in data["candidates"]])
    expected = dags(probabilities, memory.embeddings(), 5, 0.5, 0.9, *view_layout(memory.views))
    assert [r["view"] for r in data["selected"]] == [data["candidates"][i]["view"] for i in expected.indices]
    assert data["fallback"] == expected.fallback


def test_table_output_and_report(base_args, tmp_path):
    out = tmp_path / "report"
    result = runner.invoke(app, ["select", *base_args, "--out", str(out), "-k", "3"])
    assert result.exit_code == 0, result.output
    assert "fallback:" in result.output and f"report: {out / 'report.html'}" in result.output
    selection = json.loads((out / "selection.json").read_text())
    page = (out / "report.html").read_text()

    class Refs(HTMLParser):
        refs: list[str] = []

        def handle_starttag(self, tag, attrs):
            self.refs += [v for k, v in attrs if k in ("src", "href")]

    parser = Refs()
    parser.feed(page)
    assert parser.refs, "the report shows images"
    for ref in parser.refs:  # only files inside DIR, no external assets
        assert "/" not in ref and ":" not in ref and (out / ref).is_file(), ref
    for rank, row in enumerate(selection["selected"], 1):
        stem = f"{rank:02d}_{row['view'].replace('/', '_')}"
        assert f"view_{stem}.png" in parser.refs and f"where_{stem}.png" in parser.refs
        assert row["view"] in page
    assert "scores.png" in parser.refs and "timeline.png" in parser.refs
    assert QUESTION.replace('"', "&quot;") in page or QUESTION in page
    # a second report into the same folder replaces the first's views, so the folder holds one selection
    (out / "notes.txt").write_text("mine")
    again = runner.invoke(app, ["select", *base_args, "--out", str(out), "-k", "2", "--method", "rag-blip-cube"])
    assert again.exit_code == 0, again.output
    second = json.loads((out / "selection.json").read_text())["selected"]
    assert sorted(p.name for p in out.glob("view_*.png")) == sorted(
        f"view_{rank:02d}_{row['view'].replace('/', '_')}.png" for rank, row in enumerate(second, 1))
    assert len(list(out.glob("where_*.png"))) == 2 and (out / "notes.txt").read_text() == "mine"


def test_user_errors_exit_2(base_args, sample_episode_dir, tmp_path):
    cases = [
        (["select", str(tmp_path), "q?", "--model", "lite"], "no frames found"),
        (["select", *base_args[:1], "   ", *base_args[2:]], "question is empty"),
        (["select", *base_args, "-k", "31"], "k=31 but episode sample_episode has only 30 candidate views"),
        (["select", *base_args[:2], "--model", "blip2:a+", *base_args[4:]], "model spec"),
        (["select", *base_args, "--method", "nope"], "unknown method 'nope'"),
        (["select", *base_args, "--no-ingest", "--face-size", "40"], "no complete memory"),
    ]
    (tmp_path / "empty").mkdir()
    cases[0][0][1] = str(tmp_path / "empty")
    for args, message in cases:
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output, (message, result.output)
        assert "Traceback" not in result.output


def test_no_ingest_lists_existing_memories(base_args, tmp_path):
    assert runner.invoke(app, ["select", *base_args, "--json"]).exit_code == 0
    result = runner.invoke(app, ["select", *base_args, "--no-ingest", "--face-size", "40"])
    assert result.exit_code == 2 and "64px bilinear faces" in result.output and "omnieqa ingest" in result.output
    assert runner.invoke(app, ["select", *base_args, "--no-ingest"]).exit_code == 0


def test_presets_build_and_override():
    assert preset_names() == ["mmr", "multi-frame", "ours", "ours-refine", "rag-blip", "rag-blip-cube", "reqa-style"]
    ours = load_preset("ours")
    assert (ours.candidates, ours.selector.name, ours.selector.gamma, ours.selector.tau, ours.k) == \
        ("cube", "dags", 0.1, 0.97, 5)
    assert ours.model == "blip2:Salesforce/blip2-itm-vit-g-coco" and ours.fine_tuned
    assert load_preset("mmr").selector.lam == 0.5 and load_preset("multi-frame").model is None
    assert load_preset("rag-blip").candidates == "frames" and load_preset("rag-blip-cube").selector.name == "top_k"
    changed = ours.override(model="lite", k=3, gamma=0.02, tau=None)
    assert (changed.model, changed.k, changed.selector.gamma, changed.selector.tau) == ("lite", 3, 0.02, 0.97)
    with pytest.raises(PresetError, match="k"):
        ours.override(k=0)
    refine = load_preset("ours-refine")
    assert refine.refine == RefineConfig() and refine.model_dump(exclude={"name", "description", "refine"}) == \
        ours.model_dump(exclude={"name", "description", "refine"})  # the paper's method, then refined
    assert ours.override(refine=True).refine == RefineConfig() and refine.override(refine=False).refine is None
    assert ours.override(candidates="ring:4").candidates == "cube"  # the same views: the same memory
    with pytest.raises(PresetError, match="ring:N"):
        ours.override(candidates="ring:x")
    with pytest.raises(PresetError, match="steps"):
        ours.override(refine={"steps": [30, -1]})


def test_multi_frame_needs_no_model(sample_episode_dir, tmp_path):
    result = runner.invoke(app, ["select", str(sample_episode_dir), "what is here?", "--method", "multi-frame",
                                 "-k", "3", "--json", "--cache", str(tmp_path)])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert [r["view"] for r in data["selected"]] == ["000000", "000002", "000004"]
    assert data["selected"][0]["score"] is None


def test_perspective_episode_selects_whole_frames(tmp_path, seed_lite):
    from omnieqa.images import read_image, write_image
    from conftest import SAMPLE_EPISODE

    for i, src in enumerate(sorted(SAMPLE_EPISODE.glob("*.jpg"))):  # 4:3 crops: perspective frames
        write_image(tmp_path / "ep" / f"{i}.png", read_image(src)[100:400, 300:700])
    result = runner.invoke(app, ["select", str(tmp_path / "ep"), "Where is the bed?", "--model", "lite", "-k", "2",
                                 "--gamma", "0.0", "--json", "--cache", str(seed_lite(tmp_path / "cache"))])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert all(row["face"] is None and re.fullmatch(r"\d{6}", row["view"]) for row in data["selected"])


def test_every_memory_setting_of_ingest_reaches_select(sample_episode_dir, tiny_blip2, tmp_path):
    cache = tmp_path / "cache"
    ingest = runner.invoke(app, ["ingest", str(sample_episode_dir), "--model", f"blip2:local:{tiny_blip2}", "--cache",
                                 str(cache), "--face-size", "32", "--interpolation", "bicubic", "--keep",
                                 "embeddings", "--out", str(tmp_path / "ingest"), "-q"])
    assert ingest.exit_code == 0, ingest.output
    args = ["select", str(sample_episode_dir), QUESTION, "--model", f"blip2:local:{tiny_blip2}", "--cache", str(cache),
            "--face-size", "32", "--no-ingest", "-q"]
    same = runner.invoke(app, [*args, "--interpolation", "bicubic", "--keep", "embeddings", "--json"])
    assert same.exit_code == 0, same.output
    assert len(json.loads(same.stdout)["selected"]) == 5
    for other in (["--keep", "embeddings"], ["--interpolation", "bicubic"]):
        result = runner.invoke(app, [*args, *other])
        assert result.exit_code == 2, result.output
        assert "no complete memory" in result.output and "32px bicubic faces, keep embeddings" in result.output
        assert "Traceback" not in result.output and result.output.count("error:") == 1
    bad = runner.invoke(app, [*args, "--interpolation", "cubic"])
    assert bad.exit_code == 2 and "interpolation" in bad.output
