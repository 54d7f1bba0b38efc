"""A memory's views outside its layout (refined views): one SQLite database, one row per view.

    <cache>/<settings key>/views/views.sqlite
        meta(key, value)                         the format and the memory's settings key
        views(digest, name, data, checksum)      blake2b-128 of the view's name (the key), the name, the view's
                                                 features as safetensors bytes, CRC-32 of digest and bytes

Refinement probes ~140 views a question, read in one query. SQLite (WAL journal, full sync) gives what the store
must guarantee: writers of several processes (a service and an evaluation run) take turns, a write is durable
once `write` returns, and a writer killed mid-write leaves its transaction undone, so no acknowledged view is lost
and no half-written one is read. A row whose checksum fails, a database of another settings key or format, and a
damaged database file read as no views (the caller encodes them again); the next writer empties a foreign store
and replaces a damaged file. A memory that still holds the store of the older format (`store.old_views`) has it
migrated into the database once, on first open.
"""

from __future__ import annotations

import hashlib
import sqlite3
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import torch
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from .files import locked
from .old_views import OLD_FILES, read_old_views

VIEW_FORMAT = "omnieqa-views-2"
_SCHEMA = ("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
           "CREATE TABLE IF NOT EXISTS views (digest BLOB PRIMARY KEY, name TEXT, data BLOB NOT NULL, "
           "checksum INTEGER NOT NULL)")
_DAMAGED = {"SQLITE_CORRUPT", "SQLITE_NOTADB"}
Features = dict[str, torch.Tensor]
Row = tuple[bytes, str | None, bytes, int]


def name_digest(name: str) -> bytes:
    return hashlib.blake2b(name.encode(), digest_size=16).digest()


def _checksum(digest: bytes, data: bytes) -> int:
    return zlib.crc32(data, zlib.crc32(digest))


def _row(digest: bytes, name: str | None, features: Mapping[str, torch.Tensor]) -> Row:
    """The row of one view: its features ({key: (1, ...) tensor}) bit for bit as safetensors bytes. `name` is
    None for a view migrated from the older store, which kept only its name's digest."""
    data = save_safetensors({k: v.detach().cpu().contiguous() for k, v in features.items()})
    return digest, name, data, _checksum(digest, data)


class ViewStore:
    """The views of one memory (settings key) under `folder`; see the module docstring. Views are named by the
    caller ("<frame hash>-<view name>"). One thread at a time per object (processes and objects may share the
    database freely)."""

    def __init__(self, folder: Path, settings_key: str):
        self.folder = Path(folder)
        self.path = self.folder / "views.sqlite"
        self.settings_key = settings_key
        self._con: sqlite3.Connection | None = None
        self._inode: int | None = None

    def __del__(self):
        self._close()

    def read(self, names: Sequence[str]) -> dict[str, Features]:
        """The stored features of those of `names` that are stored intact (the others are left out)."""
        digests = {name_digest(n): n for n in names}
        rows = self._query(f"SELECT digest, data, checksum FROM views WHERE digest IN ({','.join('?' * len(digests))})",
                           list(digests)) if digests else None
        return {digests[d]: load_safetensors(data) for d, data, crc in rows or () if _checksum(d, data) == crc}

    def write(self, items: Sequence[tuple[str, Mapping[str, torch.Tensor]]]) -> None:
        """Store the views' features (name, {key: (1, ...) tensor}) in one transaction; the latest of a name
        wins. Durable when it returns."""
        if items:  # rows made as the insert takes them: one view's bytes at a time besides the database's
            self._insert(lambda: (_row(name_digest(n), n, features) for n, features in items), replace=True)

    def size(self) -> int:
        """Bytes of the views stored (their rows' features; the database file also holds its pages' slack)."""
        return (self._query("SELECT coalesce(sum(length(data)), 0) FROM views") or [(0,)])[0][0]

    def _query(self, sql: str, parameters: Sequence = ()) -> list[tuple] | None:
        """The rows of a query of this memory's views; None when there is no store, or it is another key's or
        damaged."""
        try:
            con = self._connection(create=False)
            if con is None or not self._ours(con):
                return None
            return con.execute(sql, parameters).fetchall()
        except sqlite3.DatabaseError as exc:
            if exc.sqlite_errorname not in _DAMAGED:
                raise
            return None

    def _insert(self, rows: Callable[[], Iterable[Row]], replace: bool) -> None:
        """Insert `rows()` in one transaction; once more into a new file if this one is damaged."""
        verb = "INSERT OR REPLACE" if replace else "INSERT OR IGNORE"
        for attempt in (0, 1):
            try:
                con = self._connection(create=True)
                with _transaction(con):
                    for statement in _SCHEMA:
                        con.execute(statement)
                    if not self._ours(con):
                        _claim(con, self.settings_key)
                    con.executemany(f"{verb} INTO views VALUES (?, ?, ?, ?)", rows())
                return
            except sqlite3.DatabaseError as exc:
                if exc.sqlite_errorname not in _DAMAGED or attempt:
                    raise
                self._replace_damaged()

    def _ours(self, con: sqlite3.Connection) -> bool:
        """Whether the database is a views store of this format and settings key (a reader may find a database
        whose first writer has not made its tables yet)."""
        if con.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'meta'").fetchone() is None:
            return False
        meta = dict(con.execute("SELECT key, value FROM meta"))
        return meta == {"format": VIEW_FORMAT, "settings_key": self.settings_key}

    def _connection(self, create: bool) -> sqlite3.Connection | None:
        """The open database (opened again when its file was replaced since); None when there is none and
        `create` is false and no store of the older format waits to be migrated."""
        inode = _inode(self.path)
        if self._con is not None and inode == self._inode:
            return self._con
        self._close()
        pending = (self.folder / OLD_FILES[1]).exists()
        if inode is None and not (create or pending):
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        self._inode = inode  # the file `_replace_damaged` removes if it turns out damaged
        con = sqlite3.connect(self.path, timeout=600, isolation_level=None, check_same_thread=False)
        try:
            _write_ahead_log(con, self.path, new=inode is None)
            con.execute("PRAGMA synchronous=FULL")  # a view is on disk when `write` returns, as a frame file is
        except BaseException:
            con.close()
            raise
        self._con, self._inode = con, _inode(self.path)
        if pending:
            self._migrate()
        return con

    def _close(self) -> None:
        if self._con is not None:
            self._con.close()
            self._con = None

    def _migrate(self) -> None:
        """Move the views of the older store into the database, once (under the old index's lock, so one process
        does it), then remove the old files. Views written since win over migrated ones."""
        with locked(self.folder / OLD_FILES[1]):
            if not (self.folder / OLD_FILES[1]).exists():
                return
            self._insert(lambda: (_row(digest, None, features) for digest, features in
                                  read_old_views(self.folder, self.settings_key)), replace=False)
            for name in reversed(OLD_FILES):  # the index first: without it, the data file is nothing
                (self.folder / name).unlink(missing_ok=True)

    def _replace_damaged(self) -> None:
        """Remove a database file SQLite finds damaged (under the database's lock, and only if no other writer
        replaced it first); readers holding it open notice the new file by its inode."""
        with locked(self.path):
            self._close()
            if _inode(self.path) == self._inode:
                for suffix in ("", "-wal", "-shm"):
                    self.path.with_name(self.path.name + suffix).unlink(missing_ok=True)


def _claim(con: sqlite3.Connection, settings_key: str) -> None:
    """Inside a transaction: make the store one of `settings_key`, emptied of any other memory's views."""
    con.execute("DELETE FROM views")
    con.execute("DELETE FROM meta")
    con.executemany("INSERT INTO meta VALUES (?, ?)", [("format", VIEW_FORMAT), ("settings_key", settings_key)])


def _write_ahead_log(con: sqlite3.Connection, path: Path, new: bool) -> None:
    """Put the database in WAL mode (a no-op once it is). Switching a new file takes an exclusive lock that
    sqlite's busy timeout does not wait for, so two processes opening a new store at once would fail with
    "database is locked": a new file is switched under the store's file lock, and an opener that meets a switch
    in progress waits for that lock and tries again."""
    if new:
        with locked(path):
            con.execute("PRAGMA journal_mode=WAL")
        return
    try:
        con.execute("PRAGMA journal_mode=WAL")
    except sqlite3.OperationalError as exc:
        if exc.sqlite_errorname != "SQLITE_BUSY":
            raise
        with locked(path):
            con.execute("PRAGMA journal_mode=WAL")


@contextmanager
def _transaction(con: sqlite3.Connection) -> Iterator[None]:
    """BEGIN IMMEDIATE (the write lock, waiting up to the connection's timeout) ... COMMIT, or ROLLBACK on error."""
    con.execute("BEGIN IMMEDIATE")
    try:
        yield
    except BaseException:
        if con.in_transaction:  # SQLite has already undone it after some errors
            con.execute("ROLLBACK")
        raise
    con.execute("COMMIT")


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except FileNotFoundError:
        return None
