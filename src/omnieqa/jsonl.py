"""JSON Lines that survive being killed: every record is flushed and fsynced; a torn last line is skipped."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterator


def read_jsonl(path: str | Path) -> Iterator[dict]:
    """The complete records of a JSONL file (none if it does not exist); unreadable lines are skipped."""
    path = Path(path)
    if not path.exists():
        return
    for line in path.read_text().splitlines():
        try:
            yield json.loads(line)
        except ValueError:
            continue


def append_jsonl(path: str | Path, *records: dict) -> None:
    """Append records, each on its own line, and make them durable before returning."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        for record in records:
            f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())
