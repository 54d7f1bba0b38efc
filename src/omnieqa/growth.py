"""Features that grow: the rows of a memory and of the memories that extend it, in capacity-doubling buffers.

A memory of n frames and every memory made by appending to it share one `Lineage`. Its buffers hold the rows of
the longest of them (the tip); a memory reads the slice of its own first rows, so later appends, which write
beyond that slice or into a new (doubled) buffer, never change what an earlier memory sees. Appending to a memory
that is not the tip (a second branch) copies its rows into a lineage of its own first. A feature too large for
RAM is a `PartedRows` (its frames' memory-mapped tensors, `omnieqa.residency`), which grows by adding parts.
"""

from __future__ import annotations

import bisect
import threading
from typing import Sequence

import numpy as np
import torch

Features = dict[str, torch.Tensor]


class PartedRows:
    """(N, ...) rows of one feature kept as parts, (n_i, ...) tensors in order (a frame's memory-mapped tensor
    each), and read by gathering: `rows[a:b]` or `rows[index]` (a 1-d integer tensor or array) is a new tensor
    of those rows. `append` adds parts in O(new); `first(n)` shares the parts, so it never sees later rows."""

    def __init__(self, parts: Sequence[torch.Tensor], length: int | None = None, ends: list[int] | None = None):
        self._parts = list(parts) if ends is None else parts
        self._ends = ends if ends is not None else np.cumsum([p.shape[0] for p in self._parts]).tolist()
        self.length = self._ends[-1] if length is None else length
        self._owner = ends is None  # `first` views share the lists, and copy them before they append

    @property
    def shape(self) -> torch.Size:
        return torch.Size((self.length, *self._parts[0].shape[1:]))

    @property
    def dtype(self) -> torch.dtype:
        return self._parts[0].dtype

    @property
    def nbytes(self) -> int:
        return self.length * self._parts[0][0].nbytes

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index) -> torch.Tensor:
        if isinstance(index, slice):
            start, stop, step = index.indices(self.length)
            if step != 1:
                raise IndexError("PartedRows slices take every row (step 1)")
            return self._gather(range(start, max(start, stop)))
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        if index.size and (index.min() < -self.length or index.max() >= self.length):
            raise IndexError(f"row index out of range for {self.length} rows")
        return self._gather(np.where(index < 0, index + self.length, index))

    def _gather(self, rows) -> torch.Tensor:
        """The rows, in order, copied out of their parts (consecutive rows of one part in one slice)."""
        out = torch.empty((len(rows), *self._parts[0].shape[1:]), dtype=self.dtype)
        i, rows = 0, np.asarray(rows, dtype=np.int64)
        while i < rows.size:
            part = bisect.bisect_right(self._ends, int(rows[i]))
            begin, end = (self._ends[part - 1] if part else 0), self._ends[part]
            j = i + 1
            while j < rows.size and rows[j] == rows[j - 1] + 1 and rows[j] < end:
                j += 1
            out[i:j] = self._parts[part][int(rows[i]) - begin:int(rows[j - 1]) - begin + 1]
            i = j
        return out

    def append(self, parts: Sequence[torch.Tensor]) -> None:
        """Add parts after the present rows (the same trailing shape and dtype)."""
        if not self._owner:  # a view's own lists first: the parts before its length, the last one cut to it
            self._parts = self.parts
            self._ends = self._ends[:len(self._parts)]
            self._ends[-1] = self.length
            self._owner = True
        for part in parts:
            self._parts.append(part)
            self._ends.append(self._ends[-1] + part.shape[0])
        self.length = self._ends[-1]

    @property
    def parts(self) -> list[torch.Tensor]:
        """The parts holding the rows, the last one cut to `length`."""
        kept = bisect.bisect_left(self._ends, self.length)
        begin = self._ends[kept - 1] if kept else 0
        return self._parts[:kept] + [self._parts[kept][:self.length - begin]]

    def first(self, n: int) -> "PartedRows":
        """The first n rows (`n` <= len), sharing the parts: later appends are never seen through it."""
        return PartedRows(self._parts, n, self._ends)


class GrowingFeatures:
    """{key: (N, ...) tensor} rows appended in amortised O(new rows): each key's buffer doubles when full."""

    def __init__(self, first: Features):
        """Takes `first` as its buffers without a copy: they are full, so the first append moves to new ones, and
        rows already there are never written again."""
        # parted rows grow in place, so the buffer is a view of them: the memory that loaded them keeps its rows
        self._buffers = {k: v.first(len(v)) if isinstance(v, PartedRows) else v for k, v in first.items()}
        self.length = next(iter(first.values())).shape[0]

    def append(self, part: Features) -> None:
        """Add the rows of `part` (the same keys, dtypes and trailing shapes) after the present ones."""
        rows = next(iter(part.values())).shape[0]
        for key, new in part.items():
            buffer = self._buffers[key]
            if isinstance(buffer, PartedRows):  # grows by its parts, the new rows' own (memory-mapped) tensors
                buffer.append(new.parts if isinstance(new, PartedRows) else [new])
                continue
            if self.length + rows > buffer.shape[0]:  # full: a buffer twice as large, the old one left to its readers
                grown = buffer.new_empty((max(2 * buffer.shape[0], self.length + rows), *buffer.shape[1:]))
                grown[:self.length] = buffer[:self.length]
                self._buffers[key] = buffer = grown
            buffer[self.length:self.length + rows] = new.to(buffer.device)
        self.length += rows

    def first(self, n: int) -> Features:
        """The first n rows of every key (views of the buffers, no copy)."""
        return {k: v.first(n) if isinstance(v, PartedRows) else v[:n] for k, v in self._buffers.items()}

    def replace(self, key: str, rows) -> None:
        """Hold `rows` (all present rows of `key`, placed elsewhere: `omnieqa.residency`) as that key's buffer;
        memories holding the old one keep reading it."""
        self._buffers[key] = rows

    def drop(self, key: str) -> None:
        """Stop holding `key` (memories holding its buffer keep reading it)."""
        del self._buffers[key]


class Lineage:
    """What a memory shares with the memories appended to it: the tip's frame count, its raw and prepared
    features when loaded, and the disk bytes of the first i frames' distinct files (`disk_bytes[i]`)."""

    def __init__(self, frames: int):
        self.frames = frames
        self.features: GrowingFeatures | None = None
        self.prepared: GrowingFeatures | None = None
        self.first_seen: dict[str, int] = {}  # frame hash -> the first frame position holding it
        self.disk_bytes: list[int] | None = None
        self.level: str | None = None  # where the tip's state features are (`omnieqa.residency`), once loaded
        self.lock = threading.RLock()  # the encoder appends while question threads may load the tip's features

    def fork(self, n: int, rows: int) -> "Lineage":
        """A lineage of its own for the memory of the first n frames (`rows` views), when one that is not the tip
        is extended: its rows are taken as views and copied by the first append, so the tip's buffers are never
        written through it."""
        fork = Lineage(n)
        fork.features = self.features and GrowingFeatures(self.features.first(rows))
        fork.prepared = self.prepared and GrowingFeatures(self.prepared.first(rows))
        fork.first_seen = {h: i for h, i in self.first_seen.items() if i < n}
        fork.disk_bytes = self.disk_bytes and self.disk_bytes[:n + 1]
        fork.level = self.level
        return fork

    def count_bytes(self, frame_hashes, sizes) -> None:
        """Extend `disk_bytes` by frames (their hashes, and their files' sizes) after the present ones."""
        for frame_hash, size in zip(frame_hashes, sizes):
            new = frame_hash not in self.first_seen
            if new:
                self.first_seen[frame_hash] = len(self.disk_bytes) - 1
            self.disk_bytes.append(self.disk_bytes[-1] + (size() if new else 0))
