"""OpenEQA evaluation: the shipped question set, resumable runs (SIGKILL included), LLM-Match, the tables."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from chat_server import ChatServer, completion
from omnieqa.cli import app
from omnieqa.config import load_method
from omnieqa.evaluation.judge import LLMMatchJudge, judge_predictions, llm_match, openeqa_truncate, parse_mark
from omnieqa.evaluation.openeqa import by_episode, category_counts, load_questions
from omnieqa.evaluation.runs import PredictionLog, read_predictions, record_key
from omnieqa.evaluation.tables import write_report
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.images import read_image, write_image

from conftest import SAMPLE_EPISODE

runner = CliRunner()
EPISODES = ["hm3d-v0/000-hm3d-AAA", "hm3d-v0/001-hm3d-BBB", "hm3d-v0/002-hm3d-MISSING"]
CATS = ["object recognition", "attribute recognition", "object localization"]


@pytest.fixture(scope="module")
def openeqa(tmp_path_factory):
    """Two OpenEQA-layout episodes of equirectangular frames with poses (turns and moves), a third missing,
    and question records in the real schema."""
    root = tmp_path_factory.mktemp("openeqa")
    photos = [read_image(p) for p in sorted(SAMPLE_EPISODE.glob("*.jpg"))]
    positions = [(0, 0, 0), (0, 0, 0), (0.5, 0, 0), (0.5, 0, 0), (1.0, 0, 0.5)]
    for e, episode in enumerate(EPISODES[:2]):
        folder = root / "frames" / episode
        for i, pos in enumerate(positions):
            frame = np.roll(photos[(i + e) % len(photos)], 97 * i, axis=1)[::4, ::4]  # 256x128
            write_image(folder / f"{i:05d}-rgb.png", np.ascontiguousarray(frame))
            pose = np.eye(4)
            pose[:3, 3] = pos
            np.savetxt(folder / f"{i:05d}.txt", pose)
    records = []
    for e, episode in enumerate(EPISODES):
        for j in range(2):
            rec = {"question": f" Where is the {['sofa', 'bed'][j]} in room {e}? ", "answer": f"answer {e}{j} ",
                   "category": CATS[(e + j) % 3], "question_id": f"q{e}{j}", "episode_history": episode}
            if rec["category"] == "object localization":
                rec["extra_answers"] = ["near the wall", "by the window", "left", "right"]
            records.append(rec)
    (root / "questions.json").write_text(json.dumps(records))
    return root


def test_shipped_question_set():
    hm3d = load_questions("hm3d")
    assert len(hm3d) == 557 and len(by_episode(hm3d)) == 63
    assert category_counts(hm3d) == Counter({"object localization": 103, "object state recognition": 90,
                                             "attribute recognition": 77, "object recognition": 75,
                                             "world knowledge": 72, "functional reasoning": 71,
                                             "spatial understanding": 69})
    assert len(load_questions("hm3d", "a-eqa")) == 184 and len(load_questions("all")) == 1636
    everything = load_questions("all")
    assert sum(q.extra_answers is not None for q in everything) == 263
    assert sum(q.extra_answers is not None for q in hm3d) == 103


def _run_args(openeqa, tiny_blip2, tiny_qwen_path, out, methods=("ours", "rag-blip-cube"), extra=""):
    args = ["eval", "run", "--frames-root", str(openeqa / "frames"), "--questions", str(openeqa / "questions.json"),
            "--answerer", f"hf:local:{tiny_qwen_path}", "--out", str(out), "--k", "1,3", "--setting", "original",
            "--setting", "no-rotation", "--cache", str(openeqa / "cache"), "--device", "cpu", "-q"]
    for m in methods:
        args += ["--method", f"{m}:model=blip2:local:{tiny_blip2},face_size=32{extra}"]
    return args


@pytest.fixture(scope="module")
def qwen_path(tmp_path_factory):
    from omnieqa.testing import make_tiny_qwen_vl

    return make_tiny_qwen_vl(tmp_path_factory.mktemp("qwen_eval"))


@pytest.fixture(scope="module")
def full_run(openeqa, tiny_blip2, qwen_path):
    out = openeqa / "full.jsonl"
    result = runner.invoke(app, _run_args(openeqa, tiny_blip2, qwen_path, out))
    assert result.exit_code == 0, result.output
    return out, result.output


def _comparable(record):
    return {k: v for k, v in record.items() if k != "seconds"}


def test_run_writes_every_prediction_once_and_reports_the_missing_episode(full_run, openeqa, tiny_blip2,
                                                                         qwen_path):
    out, output = full_run
    records = read_predictions([out])
    keys = [record_key(r) for r in records]
    assert len(keys) == len(set(keys)) == 4 * 2 * 2 * 2  # 4 present questions x 2 methods x 2 K x 2 settings
    assert output.count("002-hm3d-MISSING") == 1 and "2 questions skipped" in output
    r = next(r for r in records if r["setting"] == "no-rotation")
    assert r["frames"] == 3 and r["candidates"] == 18  # turns in place dropped: 5 frames -> 3
    raw = {q["question_id"]: q for q in json.loads((openeqa / "questions.json").read_text())}[r["question_id"]]
    assert (r["question"], r["answer"], r["extra_answers"]) == (raw["question"], raw["answer"],
                                                                raw.get("extra_answers"))
    assert r["question"] != r["question"].strip(), "the judge gets the text as OpenEQA's file holds it"
    assert set(r["seconds"]) == {"ingest", "scoring", "selection", "materialization", "answer"}
    assert len(r["selection"]["views"]) == r["k"]
    # the same command, the presets' own interpolation spelled out: the same configuration, nothing to do
    again = runner.invoke(app, [*_run_args(openeqa, tiny_blip2, qwen_path, out), "--interpolation", "bilinear"])
    assert again.exit_code == 0 and "0 predictions written, 32 already done" in again.output, again.output
    manifest_file = Path(f"{out}.run.json")
    manifest = json.loads(manifest_file.read_text())
    recorded = manifest["configuration"]
    ours = f"ours:model=blip2:local:{tiny_blip2},face_size=32"
    assert manifest["answerer"] == f"hf:local:{qwen_path}" and recorded["keep"] == "all"
    assert set(recorded["methods"]) == {ours, f"rag-blip-cube:model=blip2:local:{tiny_blip2},face_size=32"}
    method = recorded["methods"][ours]
    assert (method["candidates"], method["face_size"], method["interpolation"], method["model"], method["refine"],
            method["selector"]["gamma"], method["selector"]["tau"]) == ("cube", 32, "bilinear",
                                                                        f"blip2:local:{tiny_blip2}", None, 0.1, 0.97)

    def refused(extra, *fragments):
        before = manifest_file.read_bytes()
        result = runner.invoke(app, [*_run_args(openeqa, tiny_blip2, qwen_path, out), *extra])
        assert result.exit_code == 2, result.output
        line = result.output.strip()
        assert "\n" not in line and line.startswith(f"error: {out}: its predictions were made with"), line
        assert all(f in line for f in fragments), line
        assert manifest_file.read_bytes() == before and len(read_predictions([out])) == 32

    # resuming with other settings would count old predictions as done: refused before anything runs
    refused(["--interpolation", "nearest"], f"method {ours!r}: interpolation \"bilinear\"", "asks for \"nearest\"")
    refused(["--keep", "embeddings"], '--keep "all"', 'asks for "embeddings"')
    refused(["--answerer", "openai:other"], f"--answerer hf:local:{qwen_path}", "openai:other")
    changed = json.loads(manifest_file.read_text())  # as if the preset's tau had changed since the run
    changed["configuration"]["methods"][ours]["selector"]["tau"] = 0.5
    manifest_file.write_text(json.dumps(changed))
    refused([], f"method {ours!r}: selector.tau 0.5", "asks for 0.97")
    manifest_file.write_text(json.dumps(manifest))


# `omnieqa ARGS...` in a child that prints how many predictions its file holds after each one it writes, and waits
# (on its stdin, which nobody writes) after the STOP-th, so that a SIGKILL finds it there however slow the machine.
_ANNOUNCING = """import sys
from omnieqa.cli import app
from omnieqa.evaluation import runs
stop, append = int(sys.argv[1]), runs.PredictionLog.append
def announce(self, record):
    append(self, record)
    print(len(self.keys), flush=True)
    if len(self.keys) == stop:
        sys.stdin.read()
runs.PredictionLog.append = announce
sys.argv[1:] = sys.argv[2:]
app()
"""


def test_sigkill_then_resume_equals_uninterrupted(full_run, openeqa, tiny_blip2, qwen_path):
    out = openeqa / "killed.jsonl"
    args = _run_args(openeqa, tiny_blip2, qwen_path, out)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    with (openeqa / "killed.stderr").open("w+") as stderr:
        proc = subprocess.Popen([sys.executable, "-c", _ANNOUNCING, "5", *args], env=env, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=stderr, text=True)
        announced = [proc.stdout.readline() for _ in range(5)]
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        stderr.seek(0)
        assert announced == [f"{n}\n" for n in range(1, 6)], (announced, stderr.read()[-3000:])
    assert out.read_text().count("\n") == 5
    with out.open("a") as f:
        f.write('{"question_id": "q00", "method": "ours')  # a torn line, as a kill mid-write leaves
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    resumed = read_predictions([out])
    keys = [record_key(r) for r in resumed]
    assert len(keys) == len(set(keys)) == 32
    reference = {record_key(r): _comparable(r) for r in read_predictions([full_run[0]])}
    assert {record_key(r): _comparable(r) for r in resumed} == reference


def test_variants_reselect_from_stored_scores(full_run, openeqa, tiny_blip2, qwen_path, monkeypatch):
    from omnieqa.memory import EpisodeMemory

    calls = []
    original = EpisodeMemory.score
    monkeypatch.setattr(EpisodeMemory, "score", lambda self, q: calls.append(q) or original(self, q))
    out = openeqa / "variants.jsonl"
    result = runner.invoke(app, _run_args(openeqa, tiny_blip2, qwen_path, out, ("ours",), extra=",tau=0.5"))
    assert result.exit_code == 0, result.output
    assert calls == [], "a variant of the same model and projection must not recompute relevance"
    assert len(read_predictions([out])) == 16


def test_judge_and_report(full_run, tmp_path):
    out, _ = full_run
    records = read_predictions([out])
    with ChatServer([(200, completion("5"), 0)]) as server:
        judged = tmp_path / "judged.jsonl"
        result = runner.invoke(app, ["eval", "judge", str(out), "--judge", "openai:judge-model", "--base-url",
                                     server.url, "--out", str(judged), "-q"])
        assert result.exit_code == 0, result.output
        first_requests = len(server.requests)
        body = server.requests[0]["body"]
        assert body["temperature"] == 0.2 and body["seed"] == 1234 and body["max_tokens"] == 32
        unique_predictions = {(r["question_id"], r["prediction"]) for r in records}
        assert first_requests == len(unique_predictions), "identical predictions are judged once"
        rerun = runner.invoke(app, ["eval", "judge", str(out), "--judge", "openai:judge-model", "--base-url",
                                    server.url, "--out", str(judged), "-q"])
        assert rerun.exit_code == 0 and len(server.requests) == first_requests, "the cache is hit"
    report_dir = tmp_path / "report"
    result = runner.invoke(app, ["eval", "report", str(judged), "--out", str(report_dir), "--k", "3"])
    assert result.exit_code == 0, result.output
    judged_records = read_predictions([judged])
    assert all(r["mark"] == 5 for r in judged_records)
    # every present question scores 100; the missing episode's 2 questions count 0: 4 of 6 -> 66.7
    import csv

    table3 = list(csv.reader((report_dir / "table3.csv").read_text().splitlines()))
    assert table3[0] == ["method", "setting", "K=1", "K=3"]
    assert len(table3) == 1 + 2 * 2
    for row in table3[1:]:
        assert [round(float(v), 1) for v in row[2:]] == [66.7, 66.7]
    table4 = (report_dir / "table4.csv").read_text().splitlines()
    assert table4[0] == "method,setting,OR,AR,OSR,OL,SU,FR,WK,all"
    for name in ("table2", "table3", "table4", "table_s3", "table_s4"):
        assert (report_dir / f"{name}.md").is_file() and (report_dir / f"{name}.csv").is_file()
    assert (report_dir / "llm_match_vs_k.png").stat().st_size > 1000
    assert len((report_dir / "missing.txt").read_text().splitlines()) == 2 * 2 * 2 * 2
    s4 = (report_dir / "table_s4.csv").read_text().splitlines()
    assert s4[0] == "method,setting,ingest,scoring,selection,refinement,materialization,answer,total"


def test_tables_equal_a_direct_computation(tmp_path):
    rng = np.random.default_rng(0)
    records = []
    for q in range(12):
        for method in ("ours", "multi-frame"):
            for k in (1, 5):
                records.append({"question_id": f"q{q}", "method": method, "k": k, "setting": "original",
                                "category": CATS[q % 3], "mark": int(rng.integers(1, 6)),
                                "selection": {"fallback": ["relaxed", None, "uniform"][q % 3] if method == "ours"
                                              else None},
                                "seconds": {"answer": 1.0, "scoring": 0.5}})
    summary = write_report(records, tmp_path, k=5)
    direct = {}
    for r in records:
        direct.setdefault((r["method"], r["k"]), []).append(100 * (r["mark"] - 1) / 4)
    t3 = summary["tables"]["table3"]
    for row in t3.rows:
        assert row[2] == pytest.approx(np.mean(direct[(row[0], 1)]))
        assert row[3] == pytest.approx(np.mean(direct[(row[0], 5)]))
    t2 = summary["tables"]["table2"]
    for row in t2.rows:
        best = max((np.mean(direct[(row[0], k)]), -k) for k in (1, 5))
        assert row[2] == pytest.approx(best[0]) and row[3] == -best[1]
    t4 = summary["tables"]["table4"]
    ours = next(row for row in t4.rows if row[0] == "ours")
    headers = t4.headers
    for cat, code in (("object recognition", "OR"), ("attribute recognition", "AR"),
                      ("object localization", "OL")):
        marks = [100 * (r["mark"] - 1) / 4 for r in records if r["method"] == "ours" and r["k"] == 5
                 and r["category"] == cat]
        assert ours[headers.index(code)] == pytest.approx(np.mean(marks))
    assert ours[headers.index("SU")] is None
    s3 = summary["tables"]["table_s3"]
    relaxed = next(row for row in s3.rows if row[2] == "relaxed")
    hit = [100 * (r["mark"] - 1) / 4 for r in records if r["method"] == "ours" and r["k"] == 5
           and r["selection"]["fallback"] == "relaxed"]
    rest = [100 * (r["mark"] - 1) / 4 for r in records if r["method"] == "ours" and r["k"] == 5
            and r["selection"]["fallback"] != "relaxed"]
    assert relaxed[3] == "4 (33.3%)" and relaxed[4] == pytest.approx(np.mean(hit))
    assert relaxed[5] == pytest.approx(np.mean(rest))
    s4 = summary["tables"]["table_s4"]
    assert s4.rows[0][2:] == [0.0, 0.5, 0.0, 0.0, 0.0, 1.0, 1.5]  # ingest ... refinement (none) ... answer, total


@pytest.mark.parametrize("reply,mark", [
    ("4", 4), (" 5\n", 5), ("Your mark: 4", 4), ("your mark: 2 - close", 2),
    ("The response matches. Your mark: 5.", 5), ("4. The response is close to the answer.", 4), ("2 because", 2),
    ("**Your mark:** 4", 4), ("**Your mark: 3**", 3), ("Your mark: **2**", 2), ("**5**", 5), ("`1`", 1),
    ("### Your mark: 4", 4), ("> Your mark: 4", 4), ("*Your mark:* 5\n\nThe answer names the same object.", 5),
    ("Your mark: 3 (out of 5)", 3), ("Your mark: 4\nYour mark: 4", 4),
    ("7", 7), ("Your mark: 0", 0), ("Your mark: -1", -1),  # integers outside 1-5: the judge's mode decides
    ("Your mark: 4.5", None), ("4,5", None), ("4, 5", None), ("1-5: 3", None), ("4/5", None), ("3.5", None),
    ("Your mark: 4/5", None), ("Your mark: 3 or 4", None), ("Your mark: 3 to 4", None), ("Your mark: 2-3", None),
    ("Your mark: 3\nYour mark: 4", None), ("4\nYour mark: four", None), ("4 5", None), ("Mark -1", None),
    ("Mark: 4", None), ("I cannot judge this.", None), ("", None), ("**Your mark:**", None)])
def test_parse_mark(reply, mark):
    assert parse_mark(reply) == mark


_WRAPS = ["{}", "**{}**", "*{}*", "`{}`", "__{}__"]
_TEXTS = ["", ".", " because it matches", ". The response is close to the answer.", "\n\nIt names the sofa.",
          " (out of 5)", ": exact match"]


@settings(max_examples=400, deadline=None)
@given(st.integers(1, 5), st.sampled_from(_WRAPS), st.sampled_from(_WRAPS), st.sampled_from(_TEXTS),
       st.sampled_from(["", "The response matches. ", "### ", "> "]), st.booleans(), st.booleans())
def test_clean_markdown_marks_are_read(mark, wrap_tag, wrap_mark, text, lead, tagged, again):
    body = wrap_mark.format(mark)
    reply = (lead + wrap_tag.format("Your mark:") + " " + body if tagged else body) + text
    if again and tagged:
        reply += "\nYour mark: " + str(mark)
    assert parse_mark(reply) == mark, reply


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 9), st.integers(0, 9), st.sampled_from([".", ",", ", ", "/", "-", " - ", " or ", " to ", " "]),
       st.sampled_from(_WRAPS), st.sampled_from(["", "Your mark: ", "**Your mark:** ", "1-5: "]),
       st.sampled_from(_TEXTS))
def test_ambiguous_marks_are_not_read(a, b, joint, wrap, lead, text):
    reply = lead + wrap.format(f"{a}{joint}{b}") + text
    assert parse_mark(reply) is None, reply
    two = f"Your mark: {a}\nYour mark: {b}"
    assert parse_mark(two) == (a if a == b else None)


def test_score_formula_and_truncation():
    assert llm_match([5, 1, 3]) == pytest.approx((100 + 0 + 50) / 3)
    assert llm_match([5, None]) == pytest.approx(50.0)
    assert openeqa_truncate("It is 3.5 meters away") == "It is 3."
    assert openeqa_truncate("no period") == "no period"
    assert openeqa_truncate("It is blue. Maybe") == "It is blue." and openeqa_truncate("Blue.") == "Blue."


def test_judge_retries_garbage_then_records_a_failure(tmp_path):
    record = {"question_id": "q", "method": "m", "k": 1, "setting": "original", "question": "Where?",
              "answer": "here", "prediction": "there", "extra_answers": None}
    with ChatServer([(200, completion("hmm"), 0), (200, completion("no idea"), 0), (200, completion("??"), 0),
                     (200, completion("Your mark: 4"), 0)]) as server:
        judge = LLMMatchJudge("j", base_url=server.url, cache=tmp_path / "cache.jsonl", retries=2)
        counts = judge_predictions([record], judge, tmp_path / "out.jsonl", show_progress=False)
        assert counts == {"judged": 0, "failed": 1, "cached": 0} and len(server.requests) == 3
        assert json.loads((tmp_path / "out.jsonl").read_text())["mark"] is None
        counts = judge_predictions([record], judge, tmp_path / "out.jsonl", show_progress=False)
        assert counts["judged"] == 1, "failures are not cached: they are asked again"
        text = server.requests[0]["body"]["messages"][0]["content"]
        assert "Question: Where?" in text and "Answer: here" in text and text.endswith("Response: there")


def test_extra_answers_prompt_and_log_tolerates_torn_lines(tmp_path):
    from omnieqa.evaluation.judge import judge_prompt

    text = judge_prompt("Where is the mirror?", "by the stairs", "near stairs", ["a", "b"])
    assert "Extra Answers: ['a', 'b']" in text
    log_path = tmp_path / "p.jsonl"
    log_path.write_text(json.dumps({"question_id": "a", "method": "m", "k": 1, "setting": "original"}) + "\n{\"qu")
    log = PredictionLog(log_path)
    assert ("a", "m", 1, "original") in log and log_path.read_text().endswith("}\n")
    with pytest.raises(ValueError, match="already"):
        log.append({"question_id": "a", "method": "m", "k": 1, "setting": "original"})


def test_method_variants_parse():
    config = load_method("ours:tau=0.9,gamma=0.05,k=3")
    assert (config.name, config.selector.tau, config.selector.gamma, config.k) == \
        ("ours:tau=0.9,gamma=0.05,k=3", 0.9, 0.05, 3)
    assert load_method("mmr:lam=0.3").selector.lam == 0.3
    assert load_method("ours").selector.uniform == "temporal"
    assert load_method("ours:uniform=index").selector.uniform == "index"


def test_methods_of_one_model_share_one_memory(sample_episode_dir, tiny_blip2, tmp_path, monkeypatch):
    import omnieqa.pipeline as pipeline_module
    from omnieqa.config import load_preset
    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.pipeline import MemoryPool, Pipeline

    builds = []
    real = pipeline_module.build_memory
    monkeypatch.setattr(pipeline_module, "build_memory", lambda *a, **k: builds.append(1) or real(*a, **k))
    model, pool, episode = load_model(f"blip2:local:{tiny_blip2}", device="cpu"), MemoryPool(), load_episode(
        sample_episode_dir)
    for name in ("ours", "mmr", "rag-blip-cube"):
        config = load_preset(name).override(model=f"blip2:local:{tiny_blip2}", face_size=32)
        Pipeline(config, model=model, cache_dir=tmp_path, memories=pool, show_progress=False).select(episode, "bed?")
    assert len(builds) == 1


def test_eval_run_sets_the_memory_settings(openeqa, tiny_blip2, qwen_path, tmp_path):
    cache = tmp_path / "cache"
    args = ["eval", "run", "--frames-root", str(openeqa / "frames"), "--questions", str(openeqa / "questions.json"),
            "--answerer", f"hf:local:{qwen_path}", "--out", str(tmp_path / "preds.jsonl"), "--k", "1", "--limit", "1",
            "--method", f"ours:model=blip2:local:{tiny_blip2},face_size=32", "--cache", str(cache), "--device", "cpu",
            "--interpolation", "bicubic", "--keep", "embeddings", "-q"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    (settings,) = [json.loads(p.read_text()) for p in cache.glob("*/settings.json")]
    assert settings["projection"] == {"candidates": "cube", "face_size": 32, "interpolation": "bicubic"}
    assert settings["keep"] == "embeddings" and settings["stored_keys"] == ["embedding", "itc"]


@pytest.mark.parametrize("with_categories", [True, False], ids=["manifest-categories", "shipped-categories"])
def test_table4_counts_a_missing_prediction_as_0_in_its_category(tmp_path, with_categories):
    shipped = load_questions("hm3d")
    recog = [q for q in shipped if q.category == "object recognition"][:2]
    attrib = next(q for q in shipped if q.category == "attribute recognition")
    records = [{"question_id": q.question_id, "method": "ours", "k": 5, "setting": "original",
                "category": q.category, "mark": mark, "selection": {"fallback": None}, "seconds": {}}
               for q, mark in ((recog[0], 5), (attrib, 3))]  # recog[1]'s prediction is missing
    manifest = {"questions": [q.question_id for q in (*recog, attrib)], "methods": ["ours"], "ks": [5],
                "settings": ["original"], "shard": [0, 1]}
    if with_categories:
        manifest["categories"] = {q.question_id: q.category for q in (*recog, attrib)}
    (tmp_path / "p.jsonl.run.json").write_text(json.dumps(manifest))
    t4 = write_report(records, tmp_path / "report", k=5, manifests=[tmp_path / "p.jsonl.run.json"])["tables"]["table4"]
    row = dict(zip(t4.headers, t4.rows[0]))
    assert row["OR"] == pytest.approx(50.0) and row["AR"] == pytest.approx(50.0)
    assert row["all"] == pytest.approx(50.0)


def test_out_of_range_marks_are_clipped_by_default_and_retried_with_strict_marks(tmp_path):
    record = {"question_id": "q", "method": "m", "k": 1, "setting": "original", "question": "Where?",
              "answer": "here", "prediction": "there", "extra_answers": None}
    with ChatServer([(200, completion("Your mark: 7"), 0)]) as server:
        default = LLMMatchJudge("j", base_url=server.url, cache=tmp_path / "cache.jsonl")
        judge_predictions([record], default, tmp_path / "default.jsonl", show_progress=False)
        assert len(server.requests) == 1
        strict = LLMMatchJudge("j", base_url=server.url, cache=tmp_path / "cache.jsonl", strict_marks=True)
        counts = judge_predictions([record], strict, tmp_path / "strict.jsonl", show_progress=False)
        assert counts == {"judged": 0, "failed": 1, "cached": 0} and len(server.requests) == 1 + 3
    judged = json.loads((tmp_path / "default.jsonl").read_text())
    assert judged["mark"] == 7 and write_report([{**judged, "category": CATS[0], "selection": {}, "seconds": {}}],
                                                tmp_path / "r")["tables"]["table3"].rows[0][2] == 100.0
    assert json.loads((tmp_path / "strict.jsonl").read_text())["mark"] is None


def test_eval_judge_strict_marks_flag(full_run, tmp_path):
    out, _ = full_run
    with ChatServer([(200, completion("0"), 0)]) as server:
        args = ["eval", "judge", str(out), "--judge", "openai:j", "--base-url", server.url, "-q", "--retries", "0"]
        clipped = runner.invoke(app, [*args, "--out", str(tmp_path / "a.jsonl")])
        assert clipped.exit_code == 0 and ", 0 failures" in clipped.output, clipped.output
        strict = runner.invoke(app, [*args, "--out", str(tmp_path / "b.jsonl"), "--strict-marks"])
        assert strict.exit_code == 0 and "0 judged" in strict.output, strict.output
    assert "--strict-marks" in runner.invoke(app, ["eval", "judge", "--help"]).output


def test_layouts_and_refinement_are_methods_of_a_run(openeqa, tiny_blip2, qwen_path, tmp_path):
    """A GPU user measures the new layouts and refinement with the paper's command: they run, are recorded with
    where every view looks, and get their own rows in the tables."""
    out = tmp_path / "layouts.jsonl"
    args = _run_args(openeqa, tiny_blip2, qwen_path, out, methods=("ours-refine", "ours"),
                     extra=",candidates=ring:8")
    args[args.index("--k") + 1] = "2"
    result = runner.invoke(app, args[:args.index("--setting") + 2] + args[args.index("--setting") + 4:])
    assert result.exit_code == 0, result.output
    records = read_predictions([out])
    assert {r["method"].split(":")[0] for r in records} == {"ours-refine", "ours"} and len(records) == 2 * 4
    for r in records:
        assert r["candidates"] == 5 * 10 and len(r["selection"]["views"]) == 2  # ring:8: 10 views per frame
        refined = r["method"].startswith("ours-refine")
        assert ("refined_from" in r["selection"]) == refined and ("refinement" in r["seconds"]) == refined
        if refined:
            assert all(v.split("/")[0] == f.split("/")[0] for v, f in zip(r["selection"]["views"],
                                                                       r["selection"]["refined_from"]))
    assert load_method("ours:candidates=ring:8,refine=true").refine is not None
    assert load_method("ours-refine:refine=false").refine is None
    report = runner.invoke(app, ["eval", "report", str(out), "--out", str(tmp_path / "report")])
    assert report.exit_code == 0, report.output
    table3 = (tmp_path / "report" / "table3.md").read_text()
    assert "ours-refine:" in table3 and "| ours:" in table3


def _commands(group, path=()):
    """(command path, click command) of every command below `group`."""
    for name, command in getattr(group, "commands", {}).items():
        yield from _commands(command, (*path, name)) if hasattr(command, "commands") else [((*path, name), command)]


def test_every_command_spells_k_and_the_base_url_alike():
    import typer

    commands = dict(_commands(typer.main.get_command(app)))
    taking_k = {path for path, c in commands.items() for p in c.params if p.name in ("k", "ks")}
    taking_url = {path for path, c in commands.items() for p in c.params if p.name == "base_url"}
    assert {("select",), ("ask",), ("eval", "run"), ("eval", "report")} <= taking_k
    assert {("ask",), ("serve",), ("eval", "run"), ("eval", "judge"), ("train", "filter")} <= taking_url
    for path, command in commands.items():
        for param in command.params:
            if param.name in ("k", "ks"):
                assert {"-k", "--k"} <= set(param.opts), (path, param.opts)
            if param.name == "base_url":
                assert param.envvar == "OPENAI_BASE_URL", (path, param.envvar)



def test_a_resume_keeps_the_record_of_the_methods_it_leaves_out(openeqa, tmp_path):
    """Run two methods, resume one, then resume the other with another --interpolation: still refused, as the
    manifest kept the configuration of the method the middle run left out. Cheap: no relevance model, a fake
    answerer."""
    out = tmp_path / "p.jsonl"
    with ChatServer([(200, completion("On the sofa."), 0)]) as server:
        def run(*methods, extra=()):
            args = ["eval", "run", "--frames-root", str(openeqa / "frames"), "--questions",
                    str(openeqa / "questions.json"), "--answerer", "openai:vlm", "--base-url", server.url,
                    "--out", str(out), "-k", "1", "--limit", "1", *extra,
                    "--cache", str(tmp_path / "cache"), "-q"]
            return runner.invoke(app, [*args, *(a for m in methods for a in ("--method", m))])

        assert run("multi-frame", "multi-frame:uniform=index").exit_code == 0
        assert "0 predictions written, 1 already done" in run("multi-frame").output
        refused = run("multi-frame:uniform=index", extra=("--interpolation", "nearest"))
    assert refused.exit_code == 2, refused.output
    assert "method 'multi-frame:uniform=index': interpolation \"bilinear\"; this run asks for \"nearest\"" in \
        refused.output, refused.output
    recorded = json.loads(Path(f"{out}.run.json").read_text())["configuration"]["methods"]
    assert recorded["multi-frame:uniform=index"]["selector"]["uniform"] == "index"
    assert recorded["multi-frame"]["candidates"] == "frames" and len(read_predictions([out])) == 2


@settings(max_examples=100, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=3),
                    lambda inner: st.dictionaries(st.text("abc", min_size=1, max_size=2), inner, max_size=3),
                    max_leaves=8), st.data())
def test_first_difference_names_the_changed_setting(config, data):
    from omnieqa.evaluation.runs import first_difference

    assert first_difference(config, json.loads(json.dumps(config))) is None
    path, node = [], config
    while isinstance(node, dict) and node and data.draw(st.booleans()):
        key = data.draw(st.sampled_from(sorted(node)))
        path, node = [*path, key], node[key]
    changed = json.loads(json.dumps(config))
    if path:
        parent = changed
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = ["changed"]
    else:
        changed = ["changed"]
    assert first_difference(config, changed) == (".".join(path), node, ["changed"])
