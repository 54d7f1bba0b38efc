"""A memory's frame files: one safetensors file per frame holding its candidate views' features, named by content.

    <cache>/<settings key>/frames/<frame hash>.safetensors

A frame file is found by the blake2b-128 of its frame's bytes (`store.hashes`), so frames shared by episodes or
re-recorded unchanged are encoded once. Its safetensors metadata names the memory format, the settings key, the
frame hash and a checksum of every tensor's bytes, so a file that is foreign (another key, copied in), torn or
flipped is never read as features: `read` returns None and the caller encodes the frame again. Files are written
atomically (`store.files`), so concurrent writers of the same frame (engines' workers) are safe.
"""

from __future__ import annotations

import errno
import hashlib
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as save_safetensors

from .files import atomic_write, remove_orphans

FORMAT = "omnieqa-memory-2"
# safetensors' dtype names (its format's header)
_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
           "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
           "BOOL": torch.bool}  # the memory's format: frame files, manifests and the settings key all name it

Features = dict[str, torch.Tensor]


def tensor_checksum(tensors: Mapping[str, torch.Tensor]) -> str:
    """blake2b-128 over each tensor's name, dtype, shape and bytes (in name order), hex."""
    h = hashlib.blake2b(digest_size=16)
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(f"{key}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class FrameStore:
    """The frame files of one memory (settings key) under `root`: write, check and read per-frame features."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, frame_hash: str) -> Path:
        return self.root / "frames" / f"{frame_hash}.safetensors"

    def remove_orphans(self) -> list[Path]:
        """Remove what writers of this memory killed mid-write on this host left (`files.remove_orphans`)."""
        return [p for folder in (self.root, self.root / "frames", self.root / "episodes")
                for p in remove_orphans(folder)]

    def write(self, frame_hash: str, features: Mapping[str, torch.Tensor], settings_key: str) -> None:
        """Store a frame's features ({key: (V, ...) tensor}, V views) atomically."""
        tensors = {k: v.contiguous() for k, v in features.items()}
        metadata = {"format": FORMAT, "settings_key": settings_key, "frame_hash": frame_hash,
                    "checksum": tensor_checksum(tensors)}
        atomic_write(self.path(frame_hash), save_safetensors(tensors, metadata=metadata))

    def read(self, frame_hash: str, settings_key: str, keys: Sequence[str]) -> Features | None:
        """The frame's features, or None when the file is missing, unreadable, foreign, holds other keys than
        `keys` or fails its checksum."""
        try:
            with safe_open(self.path(frame_hash), framework="pt") as f:
                metadata = f.metadata() or {}
                if not _belongs(metadata, settings_key, frame_hash) or set(f.keys()) != set(keys):
                    return None
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except (OSError, SafetensorError):
            return None
        return tensors if metadata.get("checksum") == tensor_checksum(tensors) else None

    def map(self, frame_hash: str, settings_key: str, keys: Sequence[str]) -> Features | None:
        """As `read`, but every tensor is a view of the file's own pages (a private, read-only-in-effect memory
        map), so what is not being read stays in the page cache, which the kernel may reclaim, and out of this
        process's allocations. The checksum is verified through the map. The file must not be truncated while
        mapped (the store only ever replaces files, which leaves a mapped one intact)."""
        try:
            with open(self.path(frame_hash), "rb") as f:
                size = int.from_bytes(f.read(8), "little")
                header = json.loads(f.read(size))
            data = np.memmap(self.path(frame_hash), dtype=np.uint8, mode="c")
            metadata = header.pop("__metadata__", None) or {}
            if not _belongs(metadata, settings_key, frame_hash) or set(header) != set(keys):
                return None
            tensors = {}
            for name, info in header.items():
                begin, end = (8 + size + offset for offset in info["data_offsets"])
                tensors[name] = torch.from_numpy(data[begin:end]).view(_DTYPES[info["dtype"]]).reshape(info["shape"])
        except OSError as exc:
            if exc.errno == errno.ENOMEM:  # out of maps or address space: the file is fine, re-encoding it is not
                raise
            return None
        except (ValueError, KeyError, TypeError, RuntimeError):
            return None
        return tensors if metadata.get("checksum") == tensor_checksum(tensors) else None

    def looks_complete(self, frame_hash: str, settings_key: str) -> bool:
        """Cheap check at build time (the header only): the file exists, belongs to this key, and its header
        parses and covers the file exactly (both checked by safetensors' own reader)."""
        try:
            with safe_open(self.path(frame_hash), framework="pt") as f:
                return _belongs(f.metadata() or {}, settings_key, frame_hash)
        except (OSError, SafetensorError):
            return False

    def disk_bytes(self, frame_hashes: Sequence[str]) -> int:
        """Bytes on disk of these frames' files (each counted once)."""
        return sum(self.path(h).stat().st_size for h in set(frame_hashes))


def _belongs(metadata: dict, settings_key: str, frame_hash: str) -> bool:
    """Whether a frame file's metadata names this format, settings key and frame."""
    return (metadata.get("format") == FORMAT and metadata.get("settings_key") == settings_key
            and metadata.get("frame_hash") == frame_hash)
