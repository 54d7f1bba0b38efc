"""The paper's tables and figure from judged predictions, as Markdown and CSV.

- Table 2: best LLM-Match over K per method and setting (and the K that gives it);
- Table 3: the full sweep over K;
- Table 4: LLM-Match per category (OR, AR, OSR, OL, SU, FR, WK) at one K;
- Table S3: how often each DAGS fallback fired, and the LLM-Match of the questions where it did and did not;
- Table S4: seconds per question of each stage, from the recorded timings;
- llm_match_vs_k.png: LLM-Match against K for every method and setting.

Expected predictions come from the runs' manifests (`<predictions>.run.json`); one that is missing counts as 0 and
is listed in `missing.txt`, in "all" and in its category's column alike (the category comes from the manifest, or
for manifests that predate it from the shipped question set), so every column counts the same questions; a judge
failure is left out of the mean and counted in the summary.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from ..selection import FALLBACKS
from ..store import atomic_write, new_figure, save_figure
from .judge import llm_match
from .openeqa import CATEGORIES, load_questions
from .runs import Key, record_key

STAGES = ("ingest", "scoring", "selection", "refinement", "materialization", "answer")


@dataclass
class Table:
    title: str
    headers: list[str]
    rows: list[list]

    def markdown(self) -> str:
        def fmt(v):
            return "-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v)
        lines = [f"### {self.title}", "", "| " + " | ".join(self.headers) + " |",
                 "|" + "|".join("---" for _ in self.headers) + "|"]
        lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in self.rows]
        return "\n".join(lines) + "\n"

    def csv(self) -> str:
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(self.headers)
        writer.writerows([["" if v is None else v for v in row] for row in self.rows])
        return buf.getvalue()


class Results:
    """Judged records indexed by key, with the keys the runs expected."""

    def __init__(self, records: Iterable[dict], expected: Iterable[Key] = (), categories: dict[str, str] | None = None):
        self.by_key: dict[Key, dict] = {record_key(r): r for r in records}
        self.expected = set(expected) | set(self.by_key)
        self.categories = {**(categories or {}), **{r["question_id"]: r["category"] for r in self.by_key.values()}}
        if any(q not in self.categories for q, _, _, _ in self.expected):
            shipped = {q.question_id: q.category for q in load_questions("all")}
            self.categories = {**shipped, **self.categories}

    @property
    def missing(self) -> list[Key]:
        return sorted(k for k in self.expected if k not in self.by_key)

    @property
    def failures(self) -> list[Key]:
        return sorted(k for k, r in self.by_key.items() if r.get("mark") is None)

    def groups(self) -> list[tuple[str, str]]:
        return sorted({(m, s) for _, m, _, s in self.expected})

    def ks(self) -> list[int]:
        return sorted({k for _, _, k, _ in self.expected})

    def score(self, keys: Iterable[Key]) -> float | None:
        """LLM-Match over these keys: missing ones count 0, judge failures are left out."""
        marks = []
        for key in keys:
            record = self.by_key.get(key)
            if record is None:
                marks.append(None)
            elif record.get("mark") is not None:
                marks.append(record["mark"])
        return llm_match(marks) if marks else None

    def keys(self, method: str, setting: str, k: int) -> list[Key]:
        return sorted(key for key in self.expected if key[1:] == (method, k, setting))


def table3(res: Results) -> Table:
    ks = res.ks()
    rows = [[m, s, *[res.score(res.keys(m, s, k)) for k in ks]] for m, s in res.groups()]
    return Table("Table 3: LLM-Match (%) over K", ["method", "setting", *[f"K={k}" for k in ks]], rows)


def table2(res: Results) -> Table:
    rows = []
    for m, s in res.groups():
        scored = [(res.score(res.keys(m, s, k)), k) for k in res.ks() if res.keys(m, s, k)]
        scored = [(v, k) for v, k in scored if v is not None]
        best = max(scored, key=lambda t: (t[0], -t[1])) if scored else (None, None)
        rows.append([m, s, best[0], best[1]])
    return Table("Table 2: best LLM-Match (%) over K", ["method", "setting", "LLM-Match", "best K"], rows)


def table4(res: Results, k: int) -> Table:
    codes = list(CATEGORIES.values())
    rows = []
    for m, s in res.groups():
        keys = res.keys(m, s, k)
        per = [res.score([key for key in keys if CATEGORIES.get(res.categories.get(key[0], ""), "") == c])
               for c in codes]
        rows.append([m, s, *per, res.score(keys)])
    return Table(f"Table 4: LLM-Match (%) per category at K={k}", ["method", "setting", *codes, "all"], rows)


def table_s3(res: Results, k: int) -> Table:
    rows = []
    for m, s in res.groups():
        keys = [key for key in res.keys(m, s, k) if key in res.by_key]
        fired = {key: res.by_key[key]["selection"].get("fallback") for key in keys}
        if not any(fired.values()):
            continue
        for name in FALLBACKS:
            hit = [key for key in keys if fired[key] == name]
            rest = [key for key in keys if fired[key] != name]
            share = f"{len(hit)} ({100.0 * len(hit) / len(keys):.1f}%)"
            rows.append([m, s, name, share, res.score(hit) if hit else None, res.score(rest) if rest else None])
    return Table(f"Table S3: DAGS fallbacks at K={k}", ["method", "setting", "fallback", "questions",
                                                       "triggered", "not triggered"], rows)


def table_s4(res: Results, k: int) -> Table:
    rows = []
    for m, s in res.groups():
        records = [res.by_key[key] for key in res.keys(m, s, k) if key in res.by_key]
        if not records:
            continue
        means = [sum(r["seconds"].get(stage, 0.0) for r in records) / len(records) for stage in STAGES]
        rows.append([m, s, *[round(v, 4) for v in means], round(sum(means), 4)])
    return Table(f"Table S4: seconds per question at K={k}", ["method", "setting", *STAGES, "total"], rows)


def figure_vs_k(res: Results, path: Path) -> Path:
    fig, ax = new_figure(7.0, 4.0)
    ks = res.ks()
    for m, s in res.groups():
        values = [res.score(res.keys(m, s, k)) for k in ks]
        ax.plot(ks, [float("nan") if v is None else v for v in values], marker="o", label=f"{m} ({s})")
    ax.set_xlabel("K (selected views)")
    ax.set_ylabel("LLM-Match (%)")
    ax.set_xticks(ks)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def read_manifests(manifests: Sequence[Path]) -> tuple[set[Key], dict[str, str]]:
    """Every key the runs of these manifests set out to predict (a file holds one manifest or a list), and the
    category of each question they name (where the manifest records it)."""
    keys: set[Key] = set()
    categories: dict[str, str] = {}
    for path in manifests:
        loaded = json.loads(Path(path).read_text())
        for m in loaded if isinstance(loaded, list) else [loaded]:
            keys |= {(q, meth, k, s) for q in m["questions"] for meth in m["methods"] for k in m["ks"]
                     for s in m["settings"]}
            categories.update(m.get("categories", {}))
    return keys, categories


def write_report(records: Sequence[dict], out: str | Path, k: int = 5, manifests: Sequence[Path] = ()) -> dict:
    """Write every table (Markdown and CSV), the figure and missing.txt into `out`; returns a summary."""
    out = Path(out)
    res = Results(records, *read_manifests(manifests))
    tables = {"table2": table2(res), "table3": table3(res), "table4": table4(res, k), "table_s3": table_s3(res, k),
              "table_s4": table_s4(res, k)}
    markdown = []
    for name, table in tables.items():
        atomic_write(out / f"{name}.csv", table.csv().encode())
        atomic_write(out / f"{name}.md", table.markdown().encode())
        markdown.append(table.markdown())
    atomic_write(out / "report.md", "\n".join(markdown).encode())
    figure_vs_k(res, out / "llm_match_vs_k.png")
    atomic_write(out / "missing.txt", "".join(f"{q}\t{m}\tk={kk}\t{s}\n" for q, m, kk, s in res.missing).encode())
    return {"predictions": len(res.by_key), "missing": len(res.missing), "judge_failures": len(res.failures),
            "tables": {name: t for name, t in tables.items()}}
