"""LLM-Match, OpenEQA's judge: an LLM marks each prediction 1-5 against the reference answer.

By default exactly OpenEQA's `openeqa/evaluation/llm_match.py`: its two prompts (`mmbench.txt`; `mmbench-extra.txt`
when the record has extra answers, `extra_answers is not None`), read and stripped as its `load_prompt` does and
filled by `str.format` with the question, answer and extra answers as the question file holds them (unstripped;
the extra answers as a Python list) and the prediction; sent as one user message with a plain string content,
temperature 0.2, seed 1234, 32 tokens; any `openai:` judge (the paper used gpt-4-turbo-2024-04-09, OpenEQA
gpt-4-1106-preview; a local vLLM model works too). A mark outside 1-5 is kept and clipped into 1-5 by the score,
as OpenEQA's `evaluate-predictions.py` does; `strict_marks` instead asks again for such a reply.

A reply is read only when it holds one unambiguous integer: the reply itself, or its leading integer followed by
text ("4", "**4**", "4. close enough"), or the number after "Your mark:" ("**Your mark:** 4"; every "Your mark:"
in the reply must agree). Markdown emphasis, code marks and heading or quote marks are ignored. A decimal, a list,
a range or a fraction ("Your mark: 4.5", "4,5", "1-5: 3", "4/5") is ambiguous: it is asked again and, if still
unusable, recorded as a failure and reported: never a crash, never a silent score. Before judging, every
prediction is cut after its last period, as OpenEQA's `evaluate-predictions.py` does (it turns "3.5 meters" into
"3." and "It is blue. Maybe" into "It is blue."); `openeqa_truncation=False` judges predictions as they are.
Judgements are cached by (judge model, prompt, question, answer, extra answers, prediction), so a second method
with the same prediction costs nothing.

Score of a set: the mean of 100 * (clip(mark, 1, 5) - 1) / 4 over the judged questions; missing predictions count
as 0.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

from ..answer.openai_api import OpenAIAnswerer
from ..store import append_jsonl, read_jsonl, replacing
from ..progress import progress_bar

_MARKUP = re.compile(r"[*_`]+|^[ \t]*(?:#+|>)", re.MULTILINE)  # emphasis, code, heading and quote marks
_TAG = re.compile(r"your mark\s*:", re.IGNORECASE)
_INTEGER = re.compile(r"\s*(-?\d+)")
# What may not follow a mark: another number joined by a decimal point, comma, slash, colon, dash or word
# ("4.5", "4,5", "4/5", "1-5: 3", "3 or 4"), or right after it ("4 5").
_AMBIGUOUS = re.compile(r"(?:\s*[.,/:;]\s*|\s*[-\u2013\u2014~]\s*|\s+(?:to|or|and)\s+|\s*)\d", re.IGNORECASE)


def _mark_at(text: str, position: int) -> int | None:
    found = _INTEGER.match(text, position)
    if found is None or _AMBIGUOUS.match(text, found.end()):
        return None
    return int(found.group(1))


def parse_mark(reply: str) -> int | None:
    """The integer mark of a judge's reply (any value: the range is the caller's rule), or None when the reply
    holds none or is ambiguous (see the module docstring)."""
    text = _MARKUP.sub(" ", reply)
    tags = list(_TAG.finditer(text))
    marks = {_mark_at(text, t.end()) for t in tags} if tags else {_mark_at(text, 0)}
    return marks.pop() if len(marks) == 1 else None


def llm_match(marks: Iterable[int | None]) -> float:
    """Mean of 100 * (clip(mark, 1, 5) - 1) / 4, OpenEQA's formula; None (a missing prediction) counts as 0."""
    values = [0.0 if m is None else 100.0 * (min(max(m, 1), 5) - 1) / 4.0 for m in marks]
    return sum(values) / len(values) if values else float("nan")


def openeqa_truncate(prediction: str) -> str:
    """The reference code's cut: everything after the last period goes (a prediction without a period, or whose
    last character is its last period, is kept whole)."""
    end = prediction.rfind(".")
    return prediction[:end + 1] if 0 <= end < len(prediction) - 1 else prediction


def _prompt(name: str) -> str:
    return resources.files("omnieqa.evaluation").joinpath(f"data/{name}.txt").read_text().strip()


def judge_prompt(question: str, answer: str, prediction: str, extra_answers: Sequence[str] | None = None) -> str:
    """OpenEQA's judge prompt, byte for byte: the template chosen by `extra_answers is None`, stripped, filled."""
    name = "mmbench" if extra_answers is None else "mmbench-extra"
    return _prompt(name).format(question=question, answer=answer, prediction=prediction,
                                extra_answers=None if extra_answers is None else list(extra_answers))


@dataclass(frozen=True)
class Judgement:
    mark: int | None
    reply: str
    attempts: int
    cached: bool = False


class LLMMatchJudge:
    """An `openai:` judge with a JSONL cache of its judgements. `openeqa_truncation`: cut each prediction after
    its last period first, as OpenEQA's reference script does (the default)."""

    def __init__(self, model: str, base_url: str | None = None, cache: str | Path | None = None,
                 retries: int = 2, openeqa_truncation: bool = True, strict_marks: bool = False, **client_kwargs):
        self.client = OpenAIAnswerer(model, base_url=base_url, temperature=0.2, seed=1234, **client_kwargs)
        self.model, self.retries, self.truncation = model, retries, openeqa_truncation
        self.strict_marks = strict_marks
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
        if key in self.cache and self.usable(self.cache[key]["mark"]):
            entry = self.cache[key]
            return Judgement(entry["mark"], entry["reply"], 0, cached=True)
        reply = ""
        for attempt in range(1, self.retries + 2):
            reply = self.client.chat([{"role": "user", "content": prompt}], max_new_tokens=32).text
            mark = parse_mark(reply)
            if self.usable(mark):
                self._remember(key, mark, reply)
                return Judgement(mark, reply, attempt)
        return Judgement(None, reply, self.retries + 1)

    def usable(self, mark: int | None) -> bool:
        """A parsed mark is kept: any integer (the score clips it into 1-5), or with `strict_marks` only 1-5."""
        return mark is not None and (not self.strict_marks or 1 <= mark <= 5)

    def _remember(self, key: str, mark: int, reply: str) -> None:
        entry = {"key": key, "mark": mark, "reply": reply}
        self.cache[key] = entry
        if self.cache_path:
            append_jsonl(self.cache_path, entry)


def judge_predictions(records: Sequence[dict], judge: LLMMatchJudge, out: str | Path,
                      show_progress: bool = True) -> dict:
    """Judge every record and write them, each with "mark" (None for a failure), "judge_reply" and
    "openeqa_truncation" (whether the judge saw the prediction cut after its last period), to `out`.
    Returns counts: judged, failed, cached."""
    counts = {"judged": 0, "failed": 0, "cached": 0}
    with replacing(Path(out)) as tmp, tmp.open("w") as f:  # a killed judge leaves the old file, or none
        for record in progress_bar(records, len(records), f"judging with {judge.model}", enabled=show_progress):
            verdict = judge.judge(record)
            counts["cached"] += verdict.cached
            counts["judged" if verdict.mark is not None else "failed"] += 1
            f.write(json.dumps({**record, "mark": verdict.mark, "judge": judge.model,
                                "judge_reply": verdict.reply, "openeqa_truncation": judge.truncation}) + "\n")
    return counts
