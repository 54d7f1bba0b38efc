"""Content hashes of files, and when a hash recorded earlier may be trusted instead of reading the file again.

A file's content hash is only reused when nothing about the file can have changed since it was hashed:
- its device, inode, size, mtime and ctime are those recorded. Rewriting a file and restoring its mtime (`cp -p`,
  `rsync -a`, `touch -r`) still moves its ctime (which no user tool can set) or its inode;
- it was last changed (ctime) more than `RESOLUTION_NS` before the record was taken, so a write in the same
  timestamp tick as the hashing, which leaves every timestamp as recorded, cannot go unseen. 2 s is the coarsest
  common file-timestamp granularity (FAT); ext4, XFS, btrfs and tmpfs tick every few milliseconds.
Anything else is read and hashed again.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

RESOLUTION_NS = 2_000_000_000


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


def file_hash(path: str | Path) -> str:
    """blake2b-128 of a file's bytes, hex."""
    h = hashlib.blake2b(digest_size=16)
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _host() -> str:
    return hashlib.blake2b(socket.gethostname().encode(), digest_size=4).hexdigest()


def _writer() -> str:
    """This process as the writer of a temporary file: its pid and a digest of its host's name."""
    return f"w{os.getpid()}@{_host()}"


_ORPHAN = re.compile(r"^\..+\.w(\d+)@([0-9a-f]{8})\.[^.]*\.tmp$")


def _claim(path: Path, make) -> Path:
    """A new temporary name beside `path`, named after its writer (`remove_orphans` reads the name), made by
    `make(name)` (which raises FileExistsError when the name is taken)."""
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{_writer()}.{secrets.token_hex(4)}.tmp"
        try:
            make(tmp)
            return tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path}")


def _create(tmp: Path) -> None:
    # Mode 0o666 less the process's umask (the kernel applies it), the permissions any new file gets: mkstemp's
    # 0600 would hide a cache shared by a cluster's users, or frames a web server serves.
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))


def publish(tmp: Path, path: Path) -> None:
    """Rename the finished temporary `tmp` onto `path` (on the same file system) durably: its bytes are synced
    first, and `path`'s folder after the rename, so a crash leaves either the old file or the whole new one, never
    an empty name."""
    fsync_path(tmp)
    os.replace(tmp, path)
    fsync_path(path.parent)


def fsync_path(path: Path) -> None:
    """fsync a file or a folder (a folder: the names in it, after a rename or a mkdir)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def replacing(path: Path) -> Iterator[Path]:
    """A new temporary path beside `path` to write, for writers that need a path (an exporter): renamed onto
    `path` by `publish` when the block ends, removed when it raises. A killed writer leaves only the temporary
    file, named after it, which `remove_orphans` takes away."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _claim(path, _create)
    try:
        yield tmp
        publish(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def scratch_folder(path: Path) -> Iterator[Path]:
    """A new empty folder beside `path` for a writer's intermediate files, named as `replacing` names temporary
    files (so `remove_orphans` takes away a killed writer's), removed with its contents when the block ends."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _claim(path, Path.mkdir)
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_temp(folder: Path, name: str, data: bytes) -> Path:
    """`data` in a new temporary file of `folder`, named after `name` and this process as its writer (as
    `replacing` names them, so `remove_orphans` takes a killed writer's away); a failed write leaves nothing. The
    caller `publish`es it into place, or removes it."""
    tmp = _claim(folder / name, _create)
    try:
        tmp.write_bytes(data)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` through `replacing`: a killed writer leaves no torn file, only a temporary one
    named after it, which `remove_orphans` takes away. The file gets the mode the umask gives a new file."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)


def remove_orphans(folder: Path) -> list[Path]:
    """Remove the temporary files and folders of `replacing`, `scratch_folder` and `atomic_write` in `folder`
    whose writer was a process of this host that no longer runs (killed mid-write); those of live writers and of
    other hosts are left, and so is one whose pid a new process has taken (never a live writer's file). Returns
    what it removed."""
    host = _host()
    removed = []
    for tmp in folder.glob(".*.tmp") if folder.is_dir() else ():
        match = _ORPHAN.match(tmp.name)
        if match is None or match.group(2) != host or _alive(int(match.group(1))):
            continue
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process
    return True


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


def hash_recorded(path: str | Path, record: dict | None = None) -> dict:
    """{"stat", "checked", "hash"} of `path`: `record` itself when it may be trusted, else a new record whose stat
    is taken before the bytes are read (so a write during hashing shows as a changed ctime next time)."""
    if trusted_hash(path, record) is not None:
        return record
    checked = time.time_ns()
    stat = Path(path).stat()
    return {"stat": _signature(stat), "checked": checked, "hash": file_hash(path)}


class HashLedger:
    """Recorded content hashes of files by resolved path, kept in one JSON file (e.g. a checkpoint folder's
    weights, gigabytes that would otherwise be read on every load). An unreadable or unwritable ledger only costs
    re-hashing."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path else default_cache_dir() / "file-hashes.json"

    def hashes(self, files: list[Path]) -> list[str]:
        """The content hash of each file, re-read only where the ledger's record cannot be trusted."""
        try:
            records = json.loads(self.path.read_text())
            if not isinstance(records, dict):
                records = {}
        except (OSError, ValueError):
            records = {}
        keys = [str(Path(f).resolve()) for f in files]
        fresh = {key: hash_recorded(f, records.get(key)) for key, f in zip(keys, files)}
        if any(records.get(key) is not record for key, record in fresh.items()):
            try:
                atomic_write(self.path, json.dumps({**records, **fresh}).encode())
            except OSError:
                pass
        return [fresh[key]["hash"] for key in keys]
