"""LLM-Match as OpenEQA's reference scorer computes it, end to end through `omnieqa eval judge` and `eval report`.

The reference is transcribed below from facebookresearch/open-eqa (commit cfa3fce): `evaluate-predictions.py`
(the cut after the last period, the final score), `openeqa/evaluation/llm_match.py` (`get_llm_match_score`,
`parse_score`), `openeqa/utils/prompt_utils.py` (`load_prompt`) and `openeqa/utils/openai_utils.py`
(`prepare_openai_messages`). It is written out here, not imported from omnieqa, so the two are computed apart.
"""

from __future__ import annotations

import csv
import hashlib
import json
from importlib import resources
from typing import Optional

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from chat_server import ChatServer, completion
from omnieqa.cli import app
from omnieqa.evaluation.judge import llm_match, openeqa_truncate
from omnieqa.evaluation.openeqa import load_questions

runner = CliRunner()
OPENEQA_PROMPT_SHA256 = {"mmbench": "a63274694c309114cbd5176d2f9b94b62cf1f5148027f0020b30c1c18003d2b2",
                         "mmbench-extra": "fd48618d80170815174387ae64592038cba3e412a8de0cea16b3e35064cab71c"}


# ---- the reference, transcribed ----

def _prompt_file(name):
    return resources.files("omnieqa.evaluation").joinpath(f"data/{name}.txt")


def load_prompt(name: str):
    with _prompt_file(name).open("r") as f:
        return f.read().strip()


def prepare_openai_messages(content: str):
    return [{"role": "user", "content": content}]


def parse_score(output: str, tag: str = "Your mark:") -> str:
    if output.isdigit():
        return int(output)
    start_idx = output.find(tag)
    if start_idx == -1:
        raise ValueError("Invalid output string: {}".format(output))
    end_idx = output.find("\n", start_idx)
    if end_idx == -1:
        return int(output[start_idx:].replace(tag, "").strip())
    return int(output[start_idx:end_idx].replace(tag, "").strip())


def get_llm_match_score(question: str, answer: str, prediction: str, extra_answers: Optional[list] = None,
                        call_openai_api=None):
    if prediction is None:
        return 0
    prompt_name = "mmbench" if extra_answers is None else "mmbench-extra"
    prompt = load_prompt(prompt_name)
    messages = prepare_openai_messages(
        prompt.format(question=question, answer=answer, prediction=prediction, extra_answers=extra_answers))
    output = call_openai_api(messages=messages)
    return parse_score(output)


def preprocess(result: dict) -> None:
    """`evaluate-predictions.py`'s "pre-process answers" step, in place."""
    if result["answer"]:
        # remove anything after the last period
        end_idx = result["answer"].rfind(".")
        if end_idx >= 0 and end_idx + 1 < len(result["answer"]):
            result["answer"] = result["answer"][: end_idx + 1]


def evaluate_predictions(dataset: list, results: list, call_openai_api) -> float:
    """`evaluate-predictions.py`'s main() without its files: the final score printed."""
    question_id_to_item = {item["question_id"]: item for item in dataset}
    results_question_ids = [item["question_id"] for item in results]
    question_id_to_result = {result["question_id"]: dict(result) for result in results}
    all_scores = {}
    for question_id in results_question_ids:
        item = question_id_to_item[question_id]
        result = question_id_to_result[question_id]
        extra_answers = item["extra_answers"] if "extra_answers" in item else None
        preprocess(result)
        score = get_llm_match_score(question=item["question"], answer=item["answer"], prediction=result["answer"],
                                    extra_answers=extra_answers, call_openai_api=call_openai_api)
        all_scores[question_id] = score
    scores = np.array(list(all_scores.values()))
    scores = 100.0 * (np.clip(scores, 1, 5) - 1) / 4
    return float(np.mean(scores))


# ---- a judge whose mark depends on the prompt, out of range included ----

def fake_reply(prompt: str) -> str:
    """A mark in -1..7 drawn from the prompt; marks 0-7 are sometimes bare, as a judge may reply."""
    digest = hashlib.sha256(prompt.encode()).digest()
    mark = digest[0] % 9 - 1
    return str(mark) if mark >= 0 and digest[1] % 2 else f"Your mark: {mark}"


# None: no prediction at all (missing from the predictions file; the reference's result holds None)
PREDICTIONS = ["The sofa is near the window. It is blue", "3.5 meters", "", "It is blue.", "no period at all",
               "In the kitchen.\n", "a. b. c", None, " Leading space, {braces} and 'quotes'. ", "..."]


def _shipped_dataset() -> list:
    return json.loads(resources.files("omnieqa.evaluation").joinpath("data/open-eqa-v0.json").read_text())


def test_shipped_prompts_are_openeqas_files():
    for name, digest in OPENEQA_PROMPT_SHA256.items():
        assert hashlib.sha256(_prompt_file(name).read_bytes()).hexdigest() == digest


def test_questions_load_as_the_file_holds_them():
    raw = {item["question_id"]: item for item in _shipped_dataset()}
    questions = load_questions("all")
    for q in questions:
        item = raw[q.question_id]
        assert (q.question, q.answer, q.category, q.episode_history) == (
            item["question"], item["answer"], item["category"], item["episode_history"])
        assert q.judge_fields["extra_answers"] == item.get("extra_answers")
    assert sum(q.question != q.question.strip() for q in questions if q.source == "hm3d") == 7


def _judge_and_report(tmp_path, records, manifest, *flags):
    tmp_path.mkdir(parents=True, exist_ok=True)
    preds, judged, report = tmp_path / "preds.jsonl", tmp_path / "judged.jsonl", tmp_path / "report"
    preds.write_text("".join(json.dumps(r) + "\n" for r in records))
    (tmp_path / "preds.jsonl.run.json").write_text(json.dumps(manifest))
    respond = lambda body: completion(fake_reply(body["messages"][0]["content"]))  # noqa: E731
    with ChatServer([(200, respond, 0)]) as server:
        result = runner.invoke(app, ["eval", "judge", str(preds), "--judge", "openai:judge-model", "--base-url",
                                     server.url, "--out", str(judged), "-q", *flags])
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["eval", "report", str(judged), "--out", str(report), "-k", "1"])
    assert result.exit_code == 0, result.output
    table4 = list(csv.DictReader((report / "table4.csv").read_text().splitlines()))
    assert [(row["method"], row["setting"]) for row in table4] == [("m", "original")]
    return [r["body"]["messages"] for r in server.requests], float(table4[0]["all"])


def test_judge_and_score_equal_openeqas_reference_on_all_557_hm3d_questions(tmp_path):
    dataset = _shipped_dataset()
    hm3d = [item for item in dataset if item["episode_history"].startswith("hm3d-")]
    questions = load_questions("hm3d")
    assert [q.question_id for q in questions] == [item["question_id"] for item in hm3d] and len(hm3d) == 557
    results = [{"question_id": item["question_id"], "answer": PREDICTIONS[i % len(PREDICTIONS)]}
               for i, item in enumerate(hm3d)]
    sent_by_reference = []

    def reference_api(messages):
        sent_by_reference.append(messages)
        return fake_reply(messages[0]["content"])

    reference_score = evaluate_predictions(dataset, results, reference_api)
    records = [{"question_id": q.question_id, "method": "m", "k": 1, "setting": "original",
                "episode": q.episode_history, "category": q.category, **q.judge_fields, "prediction": r["answer"],
                "selection": {"fallback": None}, "seconds": {}}
               for q, r in zip(questions, results) if r["answer"] is not None]
    manifest = {"questions": [q.question_id for q in questions], "methods": ["m"], "ks": [1],
                "settings": ["original"], "shard": [0, 1],
                "categories": {q.question_id: q.category for q in questions}}
    sent, score = _judge_and_report(tmp_path, records, manifest)
    # identical predictions of one question are judged once (cached); the reference asks each time
    assert sent == list({json.dumps(m): m for m in sent_by_reference}.values())
    assert score == pytest.approx(reference_score, abs=1e-9)
    # what the test covers: both prompts, unstripped questions, out-of-range marks, cut and uncut predictions
    assert sum("extra_answers" in item for item in hm3d) == 103
    marks = {parse_score(fake_reply(m[0]["content"])) for m in sent_by_reference}
    assert {-1, 0, 6, 7} <= marks and {1, 2, 3, 4, 5} <= marks
    assert any(openeqa_truncate(p) != p for p in PREDICTIONS if p)


def test_no_openeqa_truncation_judges_predictions_whole(tmp_path):
    q = load_questions("hm3d")[0]
    record = {"question_id": q.question_id, "method": "m", "k": 1, "setting": "original", "category": q.category,
              **q.judge_fields, "prediction": "It is blue. Maybe", "selection": {"fallback": None}, "seconds": {}}
    manifest = {"questions": [q.question_id], "methods": ["m"], "ks": [1], "settings": ["original"]}
    cut, _ = _judge_and_report(tmp_path / "cut", [record], manifest)
    whole, _ = _judge_and_report(tmp_path / "whole", [record], manifest, "--no-openeqa-truncation")
    assert cut[0][0]["content"].endswith("Response: It is blue.")
    assert whole[0][0]["content"].endswith("Response: It is blue. Maybe")
    for folder, truncated in (("cut", True), ("whole", False)):
        (judged,) = [json.loads(line) for line in (tmp_path / folder / "judged.jsonl").read_text().splitlines()]
        assert judged["openeqa_truncation"] is truncated and judged["prediction"] == "It is blue. Maybe"


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=". ab\n", max_size=8))
def test_truncation_is_the_references(prediction):
    result = {"answer": prediction}
    preprocess(result)
    assert openeqa_truncate(prediction) == result["answer"]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(-3, 9), min_size=1, max_size=30))
def test_score_formula_is_openeqas_with_clipping(marks):
    scores = 100.0 * (np.clip(np.array(marks), 1, 5) - 1) / 4  # evaluate-predictions.py's final score
    assert llm_match(marks) == pytest.approx(float(np.mean(scores)), abs=1e-9)
