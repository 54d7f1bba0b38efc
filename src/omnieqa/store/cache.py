"""Where everything the project keeps lives: one cache folder, chosen by the environment or by a command's --cache.

Memories (`store.frames`, `store.views`, `store.manifests`), lite's exports and label embeddings, the hash ledger
(`store.hashes`) and the evaluation's scores all go under `default_cache_dir()`.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


def default_cache_dir() -> Path:
    """The folder that holds everything the project keeps (memories, lite's exports and label embeddings, the hash
    ledger): $OMNIEQA_CACHE (which `cache_scope` sets), else $XDG_CACHE_HOME/omnieqa, else ~/.cache/omnieqa."""
    if os.environ.get("OMNIEQA_CACHE"):
        return Path(os.environ["OMNIEQA_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "omnieqa"


@contextmanager
def cache_scope(folder: str | Path | None) -> Iterator[None]:
    """Within the block, `default_cache_dir()` is `folder` (when given, else unchanged) in this process and in the
    processes it starts (workers, a local Ray cluster): $OMNIEQA_CACHE is set to it and restored after. What a
    command's --cache names then holds everything it writes, not only the memories it passes the folder to."""
    if folder is None:
        yield
        return
    before = os.environ.get("OMNIEQA_CACHE")
    os.environ["OMNIEQA_CACHE"] = str(Path(folder).absolute())  # absolute: a worker may run in another folder
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("OMNIEQA_CACHE", None)
        else:
            os.environ["OMNIEQA_CACHE"] = before
