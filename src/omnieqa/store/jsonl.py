"""JSON Lines that survive being killed: every record is flushed and fsynced; a torn last line is skipped or cut."""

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


def cut_torn_line(path: Path) -> bytes:
    """The complete lines of a JSONL file that a killed writer may have left with a torn last line (b"" when there
    is no file): the torn line is cut off the file, so the next append starts a line of its own."""
    if not path.exists():
        return b""
    data = path.read_bytes()
    good = data.rfind(b"\n") + 1
    if good < len(data):
        with path.open("r+b") as f:
            f.truncate(good)
    return data[:good]
