"""LLM-Match, OpenEQA's judge: an LLM marks each prediction 1-5 against the reference answer.

OpenEQA's two prompts (`mmbench.txt`; `mmbench-extra.txt` when the record has extra answers), any `openai:` judge
(the paper used gpt-4-turbo-2024-04-09, OpenEQA gpt-4-1106-preview; a local vLLM model works too), temperature
0.2, seed 1234, 32 tokens. A reply is an integer (possibly followed by text) or holds `Your mark: N` anywhere;
anything else, or a mark outside
1-5, is asked again and, if still unusable, recorded as a failure and reported: never a crash, never a silent
score. Predictions are judged as they are, unless `openeqa_truncation` asks for the reference code's cut after
the last period (which turns "3.5 meters" into "3."). Judgements are cached by (judge model, prompt, question,
answer, extra answers, prediction), so a second method with the same prediction costs nothing.

Score of a set: the mean of 100 * (mark - 1) / 4 over the judged questions; missing predictions count as 0.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

from ..answer.openai_api import OpenAIAnswerer
from ..jsonl import append_jsonl, read_jsonl
from ..progress import progress_bar

_MARK = re.compile(r"your mark:\s*(-?\d+)", re.IGNORECASE)
_LEADING = re.compile(r"^\s*(-?\d+)(?!\.?\d)")  # "4", "4. close enough", but not "3.5"


def parse_mark(reply: str) -> int | None:
    """The 1-5 mark in a judge's reply, or None when there is none (or it is out of range)."""
    found = _MARK.search(reply)
    value = int(found.group(1)) if found else (int(m.group(1)) if (m := _LEADING.match(reply)) else None)
    return value if value is not None and 1 <= value <= 5 else None


def llm_match(marks: Iterable[int | None]) -> float:
    """Mean of 100 * (mark - 1) / 4; None (a missing prediction) counts as 0."""
    values = [0.0 if m is None else 100.0 * (m - 1) / 4.0 for m in marks]
    return sum(values) / len(values) if values else float("nan")


def openeqa_truncate(prediction: str) -> str:
    """The reference code's cut: everything after the last period goes."""
    return prediction[:prediction.rfind(".") + 1] if "." in prediction else prediction


def _prompt(name: str) -> str:
    return resources.files("omnieqa.evaluation").joinpath(f"data/{name}.txt").read_text()


def judge_prompt(question: str, answer: str, prediction: str, extra_answers: Sequence[str] | None = None) -> str:
    if extra_answers:
        return _prompt("mmbench-extra").format(question=question, answer=answer, prediction=prediction,
                                               extra_answers=list(extra_answers))
    return _prompt("mmbench").format(question=question, answer=answer, prediction=prediction)


@dataclass(frozen=True)
class Judgement:
    mark: int | None
    reply: str
    attempts: int
    cached: bool = False


class LLMMatchJudge:
    """An `openai:` judge with a JSONL cache of its judgements."""

    def __init__(self, model: str, base_url: str | None = None, cache: str | Path | None = None,
                 retries: int = 2, openeqa_truncation: bool = False, **client_kwargs):
        self.client = OpenAIAnswerer(model, base_url=base_url, temperature=0.2, seed=1234, **client_kwargs)
        self.model, self.retries, self.truncation = model, retries, openeqa_truncation
        self.cache_path = Path(cache) if cache else None
        self.cache = {e["key"]: e for e in read_jsonl(self.cache_path) if "key" in e} if self.cache_path else {}

    def _key(self, prompt: str, record: dict) -> str:
        payload = [self.model, prompt, record["question"], record["answer"], record.get("extra_answers"),
                   record["prediction"]]
        return hashlib.sha256(json.dumps(payload).encode()).hexdigest()

    def judge(self, record: dict) -> Judgement:
        prediction = record["prediction"]
        if self.truncation:
            prediction = openeqa_truncate(prediction)
        prompt = judge_prompt(record["question"], record["answer"], prediction, record.get("extra_answers"))
        key = self._key(prompt, {**record, "prediction": prediction})
        if key in self.cache:
            entry = self.cache[key]
            return Judgement(entry["mark"], entry["reply"], 0, cached=True)
        reply = ""
        for attempt in range(1, self.retries + 2):
            reply = self.client.complete([prompt], max_new_tokens=32).text
            mark = parse_mark(reply)
            if mark is not None:
                self._remember(key, mark, reply)
                return Judgement(mark, reply, attempt)
        return Judgement(None, reply, self.retries + 1)

    def _remember(self, key: str, mark: int, reply: str) -> None:
        entry = {"key": key, "mark": mark, "reply": reply}
        self.cache[key] = entry
        if self.cache_path:
            append_jsonl(self.cache_path, entry)


def judge_predictions(records: Sequence[dict], judge: LLMMatchJudge, out: str | Path,
                      show_progress: bool = True) -> dict:
    """Judge every record and write them, each with "mark" (None for a failure) and "judge_reply", to `out`.
    Returns counts: judged, failed, cached."""
    counts = {"judged": 0, "failed": 0, "cached": 0}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    with tmp.open("w") as f:
        for record in progress_bar(records, len(records), f"judging with {judge.model}", enabled=show_progress):
            verdict = judge.judge(record)
            counts["cached"] += verdict.cached
            counts["judged" if verdict.mark is not None else "failed"] += 1
            f.write(json.dumps({**record, "mark": verdict.mark, "judge": judge.model,
                                "judge_reply": verdict.reply}) + "\n")
    os.replace(tmp, out)
    return counts
