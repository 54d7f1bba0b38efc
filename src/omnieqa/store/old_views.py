"""Reader of the views store that memories held before `store.views` (format omnieqa-views-1), for its migration.

That store was two files under `<memory>/views/`: `store.data`, records back to back (u32 layout length, the layout
as JSON [[key, dtype, shape], ...], then each tensor's bytes, each part padded to 8 bytes), and `store.index`, a
64-byte header (format, settings key, nonce) then 40-byte entries (blake2b-128 of the view's name, the record's
offset and length, its CRC-32 seeded by the header's prefix and the digest, and the entry's own CRC-32). The latest
entry of a name wins; an entry or record that fails its CRC is not read. Only names' digests were kept.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path
from typing import Iterator

import torch

OLD_FORMAT = "omnieqa-views-1"
OLD_FILES = ("store.data", "store.index")
_HEADER_SIZE = 64
_ENTRY = struct.Struct("<16sQQI")  # name digest, record offset, record length, record CRC-32
_ENTRY_SIZE = _ENTRY.size + 4      # + the entry's own CRC-32


def read_old_views(folder: Path, settings_key: str) -> Iterator[tuple[bytes, dict[str, torch.Tensor]]]:
    """(name digest, features) of every view the old store under `folder` holds intact for `settings_key` (none
    when it is of another key), one record in memory at a time."""
    index = (folder / "store.index").read_bytes()
    prefix = f"{OLD_FORMAT} {settings_key} ".encode()
    if not index[:_HEADER_SIZE].startswith(prefix) or len(index) < _HEADER_SIZE:
        return
    seed = zlib.crc32(prefix)
    latest: dict[bytes, tuple[int, int, int]] = {}
    for start in range(_HEADER_SIZE, len(index) - _ENTRY_SIZE + 1, _ENTRY_SIZE):
        entry = index[start:start + _ENTRY.size]
        if struct.unpack_from("<I", index, start + _ENTRY.size)[0] != zlib.crc32(entry):
            break  # what a killed writer left: the entries after it were never acknowledged
        digest, *where = _ENTRY.unpack(entry)
        latest[digest] = tuple(where)
    with (folder / "store.data").open("rb") as data:
        for digest, (offset, length, crc) in latest.items():
            data.seek(offset)
            record = data.read(length)
            if len(record) == length and zlib.crc32(record, zlib.crc32(digest, seed)) == crc:
                yield digest, _decode(bytearray(record))


def _decode(record: bytearray) -> dict[str, torch.Tensor]:
    """The tensors of one record (they share its memory)."""
    (n,) = struct.unpack_from("<I", record, 0)
    offset = 4 + n + (-(4 + n) % 8)
    out = {}
    for key, dtype, shape in json.loads(bytes(record[4:4 + n])):
        dtype, count = getattr(torch, dtype), math.prod(shape)
        out[key] = torch.frombuffer(record, dtype=dtype, count=count, offset=offset).reshape(shape)
        offset += count * dtype.itemsize + (-(count * dtype.itemsize) % 8)
    return out
