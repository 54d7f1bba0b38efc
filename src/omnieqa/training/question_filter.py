"""The paper's question filter: an LLM labels each distinct question SPECIFIC or GENERIC; GENERIC ones ("What is in
the picture?") match many images and are removed after a person verifies them.

1. `classify(questions, llm, cache)`: distinct questions in batches, a few-shot prompt, labels cached in a JSONL
   so a restart asks nothing twice;
2. the GENERIC ones are written to a file, one a line, for a person to check (delete the lines that are in fact
   specific);
3. `apply_verified(pairs, verified)`: drop the pairs whose question is in the verified list.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, Sequence

from ..store import append_jsonl, atomic_write, read_jsonl
from ..progress import progress_bar

PROMPT = """You sort visual questions for training an image-question relevance model.
A question is GENERIC if it could be asked of almost any image and does not point to particular content
(e.g. "What is in the picture?", "What is this?", "Is this a photo?", "What is going on?").
It is SPECIFIC if it names or presupposes particular content (e.g. "What color is the bus?",
"How many people are on the bench?", "Is the man holding an umbrella?", "What sport is being played?").

Label every question below. Answer with one line per question, "<number>: SPECIFIC" or "<number>: GENERIC",
nothing else.

{questions}"""
_LINE = re.compile(r"^\s*(\d+)\s*[:.)-]\s*(SPECIFIC|GENERIC)\b", re.IGNORECASE | re.MULTILINE)


def classify(questions: Iterable[str], llm, cache: str | Path, batch_size: int = 50, retries: int = 2,
             show_progress: bool = True) -> dict[str, str]:
    """{question: "SPECIFIC" | "GENERIC"} for every distinct question; `llm` completes text (an answerer)."""
    cache = Path(cache)
    labels = {e["question"]: e["label"] for e in read_jsonl(cache) if "question" in e and "label" in e}
    todo = sorted({q.strip() for q in questions} - set(labels))
    chunks = [todo[i:i + batch_size] for i in range(0, len(todo), batch_size)]
    for chunk in progress_bar(chunks, len(chunks), "classifying questions", enabled=show_progress):
        got = _ask(chunk, llm, retries)
        labels.update(got)
        append_jsonl(cache, *({"question": q, "label": label} for q, label in got.items()))
    return labels


def _ask(chunk: Sequence[str], llm, retries: int) -> dict[str, str]:
    """Labels of one batch; questions the reply leaves out are asked again, up to `retries` times."""
    got: dict[str, str] = {}
    remaining = list(chunk)
    for _ in range(retries + 1):
        if not remaining:
            break
        listing = "\n".join(f"{i}. {q}" for i, q in enumerate(remaining, 1))
        reply = llm.complete([PROMPT.format(questions=listing)], max_new_tokens=8 * len(remaining) + 16).text
        for number, label in _LINE.findall(reply):
            index = int(number) - 1
            if 0 <= index < len(remaining):
                got[remaining[index]] = label.upper()
        remaining = [q for q in remaining if q not in got]
    return got


def write_generic(labels: dict[str, str], path: str | Path) -> int:
    """The GENERIC questions, one a line, for a person to verify; returns how many."""
    generic = sorted(q for q, label in labels.items() if label == "GENERIC")
    atomic_write(Path(path), "".join(q + "\n" for q in generic).encode())
    return len(generic)


def read_verified(path: str | Path) -> set[str]:
    return {line.strip() for line in Path(path).read_text().splitlines() if line.strip()}


def apply_verified(pairs: Sequence, verified: set[str]) -> list:
    """The pairs whose question is not in the verified GENERIC list."""
    return [p for p in pairs if p.question.strip() not in verified]
