"""The store of one memory's views outside its layout (refined views): one append-only data file and its index.

Refinement probes ~140 views a question; one file per view made reading them cost more than scoring them. Here a
memory's views live in two files under `<memory>/views/`:

    store.data    records, back to back: u32 layout length, the layout (JSON: [[key, dtype, shape], ...]), then
                  each tensor's bytes in that order, padded to 8 bytes
    store.index   a header naming the format and the memory's settings key (and a nonce, new whenever the
                  store is emptied, so readers know to start again), then one fixed 40-byte entry per
                  record: blake2b-128 of the view's name, offset and length of its record, the CRC-32 of the name
                  digest and the record (seeded by the header), and the entry's own CRC-32

A reader takes the index entries it finds complete and valid, and reads a record with one `pread`; a record is
returned only if its length and CRC-32 match its entry, so a record of another key, cut short or overwritten is
never read as features (the caller re-encodes the view). Writers append under an exclusive `fcntl.flock` on the
index, so processes sharing a memory (a service and an evaluation run) never interleave: under the lock a writer
first drops what a killed writer left (a partial entry, records with no entry, entries past the data's end) by
truncating both files, then appends its records, syncs them, and only then appends and syncs their entries. The
latest entry of a name wins.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Mapping, NamedTuple, Sequence

import torch

from .models.base import Features

VIEW_FORMAT = "omnieqa-views-1"
_HEADER_SIZE = 64
_ENTRY = struct.Struct("<16sQQI")  # name digest, record offset, record length, record CRC-32
_ENTRY_SIZE = _ENTRY.size + 4      # + the entry's own CRC-32
_ALIGN = 8


def name_digest(name: str) -> bytes:
    return hashlib.blake2b(name.encode(), digest_size=16).digest()


def _pad(n: int) -> int:
    return -n % _ALIGN


def encode_record(features: Mapping[str, torch.Tensor]) -> bytes:
    """A record of one view's features (each (1, ...) CPU tensor), bit for bit."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in features.items()}
    layout = json.dumps([[k, str(t.dtype).removeprefix("torch."), list(t.shape)] for k, t in tensors.items()],
                        separators=(",", ":")).encode()
    parts = [struct.pack("<I", len(layout)), layout, b"\0" * _pad(4 + len(layout))]
    for t in tensors.values():
        raw = t.reshape(-1).view(torch.uint8).numpy().tobytes()
        parts += [raw, b"\0" * _pad(len(raw))]
    return b"".join(parts)


class _Entry(NamedTuple):
    offset: int
    length: int
    crc: int

    @property
    def end(self) -> int:
        return self.offset + self.length


def _back_to_back(rows: list[tuple]) -> Iterator[list[tuple]]:
    """(entry, ...) rows sorted by offset, in runs whose records follow one another in the data file."""
    run: list[tuple] = []
    for row in rows:
        if run and row[0].offset != run[-1][0].end:
            yield run
            run = []
        run.append(row)
    if run:
        yield run


class _Layouts:
    """Parsed record layouts by their JSON bytes (the views of one memory share one)."""

    def __init__(self):
        self._parsed: dict[bytes, list[tuple[str, torch.dtype, tuple[int, ...], int, int]]] = {}

    def decode(self, buffer: bytearray, start: int) -> Features:
        """The features of the record at `start` in `buffer`, which passed its CRC (so `encode_record` wrote it);
        the tensors share the buffer's memory."""
        (n,) = struct.unpack_from("<I", buffer, start)
        layout = bytes(buffer[start + 4:start + 4 + n])
        fields = self._parsed.get(layout)
        if fields is None:
            fields, offset = [], 4 + n + _pad(4 + n)
            for key, dtype, shape in json.loads(layout):
                dtype = getattr(torch, dtype)
                count = math.prod(shape)
                fields.append((key, dtype, tuple(shape), offset, count))
                offset += count * dtype.itemsize + _pad(count * dtype.itemsize)
            self._parsed[layout] = fields
        return {key: torch.frombuffer(buffer, dtype=dtype, count=count, offset=start + offset).reshape(shape)
                for key, dtype, shape, offset, count in fields}


class ViewStore:
    """The views of one memory (settings key) under `folder`; see the module docstring. Views are named by the
    caller ("<frame hash>-<view name>"). One thread at a time per object (processes and objects may share the
    files freely)."""

    def __init__(self, folder: Path, settings_key: str):
        self.folder = Path(folder)
        self.data_path = self.folder / "store.data"
        self.index_path = self.folder / "store.index"
        self._prefix = f"{VIEW_FORMAT} {settings_key} ".encode()  # the header: then a nonce, new when emptied
        if len(self._prefix) + 16 > _HEADER_SIZE:
            raise ValueError(f"settings key {settings_key!r} is too long for the view store's header")
        self._seed = zlib.crc32(self._prefix)
        self._layouts = _Layouts()
        self._data_fd: int | None = None
        self._start(None)

    def __del__(self):
        if self._data_fd is not None:
            os.close(self._data_fd)

    def read(self, names: Sequence[str]) -> dict[str, Features]:
        """The stored features of those of `names` that are stored intact (the others are left out). Records that
        lie back to back (views probed together were appended together) are read with one `pread`."""
        digests = {name: name_digest(name) for name in names}
        out = self._read(digests)
        if len(out) < len(digests):  # appended by another process since, or the store was emptied and refilled
            self._refresh()
            out.update(self._read({n: d for n, d in digests.items() if n not in out}))
        return out

    def _read(self, digests: dict[str, bytes]) -> dict[str, Features]:
        wanted = sorted((self._index[d], name, d) for name, d in digests.items() if d in self._index)
        out = {}
        for run in _back_to_back(wanted):
            start = run[0][0].offset
            buffer = self._pread(start, run[-1][0].end - start)
            for entry, name, digest in run:
                at = entry.offset - start
                if at + entry.length <= len(buffer) and \
                        self._crc(digest, memoryview(buffer)[at:at + entry.length]) == entry.crc:
                    out[name] = self._layouts.decode(buffer, at)
        return out

    def write(self, items: Sequence[tuple[str, Mapping[str, torch.Tensor]]]) -> None:
        """Append the views' features (name, {key: (1, ...) tensor}) in one locked append."""
        if not items:
            return
        records = [(name_digest(name), encode_record(features)) for name, features in items]
        with self._locked() as index_fd:
            start = offset = self._repair(index_fd)
            entries = []
            for digest, record in records:
                entry = _ENTRY.pack(digest, offset, len(record), self._crc(digest, record))
                entries.append(entry + struct.pack("<I", zlib.crc32(entry)))
                offset += len(record)
            data_fd = os.open(self.data_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                os.pwrite(data_fd, b"".join(r for _, r in records), start)
                os.fsync(data_fd)  # the records are on disk before any entry points at them
            finally:
                os.close(data_fd)
            os.pwrite(index_fd, b"".join(entries), self._read_to)
            os.fsync(index_fd)
            self._take(b"".join(entries))

    def size(self) -> int:
        """Bytes on disk (data and index)."""
        return sum(p.stat().st_size for p in (self.data_path, self.index_path) if p.exists())

    def _crc(self, digest: bytes, record: bytes | bytearray) -> int:
        return zlib.crc32(record, zlib.crc32(digest, self._seed))

    def _start(self, header: bytes | None) -> None:
        """Forget every entry taken: the index to read is the one that starts with `header`."""
        self._header = header
        self._index: dict[bytes, _Entry] = {}  # by name digest
        self._read_to = _HEADER_SIZE  # index bytes taken so far
        self._end = 0  # where the last entry's record ends: records are appended in entry order

    @contextmanager
    def _locked(self) -> Iterator[int]:
        self.folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.index_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield fd
        finally:
            os.close(fd)  # releases the lock

    def _repair(self, index_fd: int) -> int:
        """Under the lock: take every valid entry, cut off what a killed writer left (a partial entry, records
        no entry points at) and return where the next record goes. A store of another format or key, or one
        whose entries point past its data (records lost with the machine), is emptied."""
        size = os.fstat(index_fd).st_size
        header = os.pread(index_fd, _HEADER_SIZE, 0)
        if len(header) < _HEADER_SIZE or not header.startswith(self._prefix):
            size = self._empty(index_fd)
        elif header != self._header or size < self._read_to:
            self._start(header)
        self._take(os.pread(index_fd, size - self._read_to, self._read_to))
        data_size = self.data_path.stat().st_size if self.data_path.exists() else 0
        if data_size < self._end:
            size, data_size = self._empty(index_fd), 0
        if size > self._read_to:
            os.ftruncate(index_fd, self._read_to)
        if data_size > self._end:
            os.truncate(self.data_path, self._end)
        return self._end

    def _empty(self, index_fd: int) -> int:
        """Under the lock: an empty store with a new header. Returns the index's size."""
        if self.data_path.exists():
            os.truncate(self.data_path, 0)
        header = (self._prefix + os.urandom(8).hex().encode()).ljust(_HEADER_SIZE)
        os.ftruncate(index_fd, 0)
        os.pwrite(index_fd, header, 0)
        self._start(header)
        return _HEADER_SIZE

    def _refresh(self) -> None:
        """Take the entries other processes appended since the last look (no lock: a partial entry is left for
        later). A new header (the store was emptied) restarts the index."""
        try:
            f = open(self.index_path, "rb")
        except FileNotFoundError:
            return
        with f:
            header = f.read(_HEADER_SIZE)
            if len(header) < _HEADER_SIZE or not header.startswith(self._prefix):
                return
            if header != self._header or os.fstat(f.fileno()).st_size < self._read_to:
                self._start(header)
            f.seek(self._read_to)
            self._take(f.read())

    def _take(self, raw: bytes) -> None:
        """Take the complete, valid entries at the start of `raw` (the index's bytes from `_read_to` on)."""
        for start in range(0, len(raw) - _ENTRY_SIZE + 1, _ENTRY_SIZE):
            entry = raw[start:start + _ENTRY.size]
            if struct.unpack_from("<I", raw, start + _ENTRY.size)[0] != zlib.crc32(entry):
                return
            digest, *fields = _ENTRY.unpack(entry)
            self._index[digest] = _Entry(*fields)
            self._end = self._index[digest].end
            self._read_to += _ENTRY_SIZE

    def _pread(self, offset: int, length: int) -> bytearray:
        """Up to `length` bytes of the data file from `offset` (fewer where it ends)."""
        if self._data_fd is None:
            try:
                self._data_fd = os.open(self.data_path, os.O_RDONLY)
            except FileNotFoundError:
                return bytearray()
        buffer = bytearray(length)
        del buffer[os.preadv(self._data_fd, [buffer], offset):]
        return buffer
