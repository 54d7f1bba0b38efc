"""Loading transformers checkpoints from a hub id or a local folder, and fingerprinting them for cache keys."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import transformers
from packaging.version import Version

from ..errors import MissingPackageError, OmniEQAError

_WEIGHT_SUFFIXES = (".safetensors", ".bin")
# transformers 4.56 renamed from_pretrained's torch_dtype to dtype.
_DTYPE_KW = "dtype" if Version(transformers.__version__) >= Version("4.56") else "torch_dtype"


class ModelLoadError(OmniEQAError):
    """A checkpoint that cannot be loaded; the message says which and what to do."""


def load_pretrained(cls, source: str, dtype=None, **kwargs):
    """`cls.from_pretrained(source)` with an error that names the source and the likely fix."""
    if dtype is not None:
        kwargs[_DTYPE_KW] = dtype
    try:
        return cls.from_pretrained(source, **kwargs)
    except ImportError as exc:  # e.g. a SentencePiece tokenizer without sentencepiece installed
        missing = MissingPackageError.from_import_error(exc, f"loading {cls.__name__} from {source!r}")
        if missing is None:
            raise
        raise missing from None
    except OSError as exc:
        where = "folder" if Path(source).exists() else "hub id"
        hint = ("check that it holds a saved checkpoint (save_pretrained)" if where == "folder" else
                "no model hub could be reached and it is not in the local cache: download it on a connected "
                "machine (`huggingface-cli download " + source + "`) or pass a local folder")
        raise ModelLoadError(f"cannot load {cls.__name__} from {where} {source!r}: {hint} ({exc})") from None


def _hash_file(path: Path, h) -> None:
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def fingerprint_of(source: str, adapter: str | None = None) -> str:
    """A short hash identifying the weights a spec loads.

    Hub ids: the id and the cached snapshot's commit. Local folders: config.json's content and each weight file's
    name, size and modification time (hashing gigabytes of weights on every load would cost seconds). Adapters
    are small and are hashed by content.
    """
    h = hashlib.sha256()
    folder = Path(source)
    if folder.is_dir():
        for path in sorted(folder.iterdir()):
            if path.name == "config.json":
                h.update(path.read_bytes())
            elif path.suffix in _WEIGHT_SUFFIXES:
                stat = path.stat()
                h.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
    else:
        h.update(json.dumps({"hub": source, "commit": _cached_commit(source)}).encode())
    if adapter:
        for path in sorted(Path(adapter).iterdir()):
            if path.is_file():
                h.update(path.name.encode())
                _hash_file(path, h)
    return h.hexdigest()[:16]


def weights_bytes(source: str) -> int | None:
    """Size of a checkpoint's weights: its weight files (a local folder) or its safetensors index (a cached hub
    snapshot); None when it cannot be told without downloading."""
    folder = Path(source)
    if folder.is_dir():
        return sum(p.stat().st_size for p in folder.iterdir() if p.suffix in _WEIGHT_SUFFIXES) or None
    try:
        from huggingface_hub import try_to_load_from_cache

        index = try_to_load_from_cache(source, "model.safetensors.index.json")
        if isinstance(index, str):
            return int(json.loads(Path(index).read_text())["metadata"]["total_size"])
        single = try_to_load_from_cache(source, "model.safetensors")
        return Path(single).stat().st_size if isinstance(single, str) else None
    except Exception:  # no hub library answer: unknown
        return None


def _cached_commit(repo_id: str) -> str | None:
    try:
        from huggingface_hub import try_to_load_from_cache

        cached = try_to_load_from_cache(repo_id, "config.json")
    except Exception:  # an id the hub library rejects has no cached commit
        return None
    return Path(cached).parent.name if isinstance(cached, str) else None
