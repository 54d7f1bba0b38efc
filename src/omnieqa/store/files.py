"""Writing files so that a killed writer never leaves a torn one: temporary names, durable renames, locks, orphans.

Every file the project writes goes through here. A writer writes a temporary file beside its target, named after
itself (`.NAME.w<pid>@<host digest>.<random>.tmp`), syncs it and renames it into place (`publish`), then syncs the
folder: a crash leaves the old file or the whole new one. A writer killed mid-write leaves only its temporary
file, which `remove_orphans` takes away once that writer is known dead (its pid gone on this host). Read-modify-
write of a shared file goes under `locked` (a `filelock` lock file beside it).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
import socket
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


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
    """A new temporary path beside `path` to write, for writers that need a path (an exporter, a figure): renamed
    onto `path` by `publish` when the block ends, removed when it raises. A killed writer leaves only the temporary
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


@contextmanager
def replacing_folder(path: Path) -> Iterator[Path]:
    """A `scratch_folder` to fill, which replaces the folder `path` (and all in it) when the block ends; a killed
    writer leaves `path` as it was and its scratch folder to `remove_orphans`."""
    with scratch_folder(path) as tmp:
        yield tmp
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)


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


def write_json(path: Path, document, indent: int | None = None, unless_same: bool = False) -> None:
    """`document` as JSON in `path`, through `atomic_write`; with `unless_same`, not when the file already holds
    exactly these bytes (a warm command then writes and syncs nothing)."""
    data = json.dumps(document, indent=indent).encode()
    if unless_same:
        try:
            if path.read_bytes() == data:
                return
        except OSError:
            pass
    atomic_write(path, data)


def new_figure(width_in: float, height_in: float):
    """(figure, axes) of a new matplotlib Figure (110 dpi, constrained layout). Before matplotlib's first import
    its config and font cache folder is put in the cache folder ($MPLCONFIGDIR, unless the user set one), so a
    report writes nothing outside it (by default matplotlib writes under the home, and where that is unwritable
    warns and makes a temporary folder on every run)."""
    from .cache import default_cache_dir

    os.environ.setdefault("MPLCONFIGDIR", str(default_cache_dir() / "matplotlib"))
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    return figure, figure.add_subplot()


def save_figure(figure, path: Path) -> Path:
    """A matplotlib figure saved at `path` (its format from the suffix, PNG without one), through `replacing`."""
    with replacing(path) as tmp:
        figure.savefig(tmp, format=path.suffix.lstrip(".") or "png")
    return path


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


@contextmanager
def locked(path: Path) -> Iterator[None]:
    """Hold the exclusive lock of `path` (the lock file `path` + ".lock", made on first use) for the block: one
    process at a time reads, changes and writes back what it guards. The lock goes with the holder, even killed."""
    from filelock import FileLock  # imported when needed: it costs a start-up ~0.1 s (it imports asyncio)

    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(f"{path}.lock"):
        yield
