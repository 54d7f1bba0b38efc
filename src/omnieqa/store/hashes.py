"""Content hashes of files, and when a hash recorded earlier may be trusted instead of reading the file again.

A file's content hash is only reused when nothing about the file can have changed since it was hashed:
- its device, inode, size, mtime and ctime are those recorded. Rewriting a file and restoring its mtime (`cp -p`,
  `rsync -a`, `touch -r`) still moves its ctime (which no user tool can set) or its inode;
- it was last changed (ctime) more than `RESOLUTION_NS` before the record was taken, so a write in the same
  timestamp tick as the hashing, which leaves every timestamp as recorded, cannot go unseen. 2 s is the coarsest
  common file-timestamp granularity (FAT); ext4, XFS, btrfs and tmpfs tick every few milliseconds.
Anything else is read and hashed again. Records live in an episode's manifest (`store.manifests`) for its frames,
and in the cache's `HashLedger` for other files read on every start (checkpoints, lite's packaged weights).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Sequence

from .cache import default_cache_dir
from .files import atomic_write, locked

RESOLUTION_NS = 2_000_000_000
DIGEST_SIZE = 16  # bytes of blake2b: the hash of frames and checkpoint files


def file_hash(path: str | Path, digest_size: int = DIGEST_SIZE) -> str:
    """blake2b of a file's bytes (`digest_size` bytes), hex."""
    h = hashlib.blake2b(digest_size=digest_size)
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _signature(stat: os.stat_result) -> str:
    return f"{stat.st_dev}:{stat.st_ino}:{stat.st_size}:{stat.st_mtime_ns}:{stat.st_ctime_ns}"


def trusted_hash(path: str | Path, record: dict | None) -> str | None:
    """The recorded hash of `path` when the rule of the module docstring allows it, else None.
    `record`: {"stat": signature, "checked": ns when the stat was taken, "hash": hex}, as `hash_recorded` returns."""
    if not record:
        return None
    try:
        stat = Path(path).stat()
        if record["stat"] == _signature(stat) and int(record["checked"]) - stat.st_ctime_ns > RESOLUTION_NS:
            return str(record["hash"])
    except (OSError, KeyError, TypeError, ValueError):
        pass
    return None


def hash_recorded(path: str | Path, record: dict | None = None, digest_size: int = DIGEST_SIZE) -> dict:
    """{"stat", "checked", "hash"} of `path`: `record` itself when it may be trusted, else a new record whose stat
    is taken before the bytes are read (so a write during hashing shows as a changed ctime next time)."""
    if trusted_hash(path, record) is not None:
        return record
    checked = time.time_ns()
    stat = Path(path).stat()
    return {"stat": _signature(stat), "checked": checked, "hash": file_hash(path, digest_size)}


class HashLedger:
    """Recorded content hashes of files by resolved path (and digest size), kept in `file-hashes.json` of a cache
    folder (e.g. a checkpoint folder's weights, gigabytes that would otherwise be read on every load). Updates are
    merged under the ledger's lock, so processes sharing a cache keep each other's records. An unreadable or
    unwritable ledger only costs re-hashing."""

    def __init__(self, cache_dir: str | Path | None = None):
        self.path = Path(cache_dir or default_cache_dir()) / "file-hashes.json"

    def hashes(self, files: Sequence[Path], digest_size: int = DIGEST_SIZE) -> list[str]:
        """The content hash of each file (hex, `digest_size` bytes of blake2b), re-read only where the ledger's
        record cannot be trusted."""
        records = self._records()
        keys = [self._key(f, digest_size) for f in files]
        fresh = {key: hash_recorded(f, records.get(key), digest_size) for key, f in zip(keys, files)}
        changed = {key: record for key, record in fresh.items() if records.get(key) is not record}
        if changed:
            try:
                with locked(self.path):
                    atomic_write(self.path, json.dumps({**self._records(), **changed}).encode())
            except OSError:
                pass
        return [fresh[key]["hash"] for key in keys]

    @staticmethod
    def _key(path: Path, digest_size: int) -> str:
        resolved = str(Path(path).resolve())
        return resolved if digest_size == DIGEST_SIZE else f"{resolved}#blake2b-{8 * digest_size}"

    def _records(self) -> dict:
        try:
            records = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return records if isinstance(records, dict) else {}
