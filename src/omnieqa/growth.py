"""Features that grow: the rows of a memory and of the memories that extend it, in capacity-doubling buffers.

A memory of n frames and every memory made by appending to it share one `Lineage`. Its buffers hold the rows of
the longest of them (the tip); a memory reads the slice of its own first rows, so later appends, which write
beyond that slice or into a new (doubled) buffer, never change what an earlier memory sees. Appending to a memory
that is not the tip (a second branch) copies its rows into a lineage of its own first.
"""

from __future__ import annotations

import threading

import torch

Features = dict[str, torch.Tensor]


class GrowingFeatures:
    """{key: (N, ...) tensor} rows appended in amortised O(new rows): each key's buffer doubles when full."""

    def __init__(self, first: Features):
        """Takes `first` as its buffers without a copy: they are full, so the first append moves to new ones, and
        rows already there are never written again."""
        self._buffers = dict(first)
        self.length = next(iter(first.values())).shape[0]

    def append(self, part: Features) -> None:
        """Add the rows of `part` (the same keys, dtypes and trailing shapes) after the present ones."""
        rows = next(iter(part.values())).shape[0]
        for key, new in part.items():
            buffer = self._buffers[key]
            if self.length + rows > buffer.shape[0]:  # full: a buffer twice as large, the old one left to its readers
                grown = buffer.new_empty((max(2 * buffer.shape[0], self.length + rows), *buffer.shape[1:]))
                grown[:self.length] = buffer[:self.length]
                self._buffers[key] = buffer = grown
            buffer[self.length:self.length + rows] = new.to(buffer.device)
        self.length += rows

    def first(self, n: int) -> Features:
        """The first n rows of every key (views of the buffers, no copy)."""
        return {k: v[:n] for k, v in self._buffers.items()}


class Lineage:
    """What a memory shares with the memories appended to it: the tip's frame count, its raw and prepared
    features when loaded, and the disk bytes of the first i frames' distinct files (`disk_bytes[i]`)."""

    def __init__(self, frames: int):
        self.frames = frames
        self.features: GrowingFeatures | None = None
        self.prepared: GrowingFeatures | None = None
        self.first_seen: dict[str, int] = {}  # frame hash -> the first frame position holding it
        self.disk_bytes: list[int] | None = None
        self.lock = threading.Lock()  # the encoder appends while question threads may load the tip's features

    def fork(self, n: int, rows: int) -> "Lineage":
        """A lineage of its own for the memory of the first n frames (`rows` views), when one that is not the tip
        is extended: its rows are taken as views and copied by the first append, so the tip's buffers are never
        written through it."""
        fork = Lineage(n)
        fork.features = self.features and GrowingFeatures(self.features.first(rows))
        fork.prepared = self.prepared and GrowingFeatures(self.prepared.first(rows))
        fork.first_seen = {h: i for h, i in self.first_seen.items() if i < n}
        fork.disk_bytes = self.disk_bytes and self.disk_bytes[:n + 1]
        return fork

    def count_bytes(self, frame_hashes, sizes) -> None:
        """Extend `disk_bytes` by frames (their hashes, and their files' sizes) after the present ones."""
        for frame_hash, size in zip(frame_hashes, sizes):
            new = frame_hash not in self.first_seen
            if new:
                self.first_seen[frame_hash] = len(self.disk_bytes) - 1
            self.disk_bytes.append(self.disk_bytes[-1] + (size() if new else 0))
