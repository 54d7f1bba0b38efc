"""Loading transformers checkpoints from a hub id or a local folder, and identifying them for cache keys.

A hub id is loaded from the hub when it answers (one metadata request, a few seconds at most), from the local
Hugging Face cache when it does not (or when HF_HUB_OFFLINE / TRANSFORMERS_OFFLINE is set), and otherwise fails at
once with one error saying what to do, instead of transformers' minute of retries. A source that looks like a path
(starts with /, . or ~, or is no valid hub id) and does not exist is reported as a missing folder.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import transformers
from packaging.version import Version

from ..collector import work_begins
from ..errors import MissingPackageError, OmniEQAError
from ..store import HashLedger
from .base import description_key
from .spec import looks_like_path

_WEIGHT_SUFFIXES = (".safetensors", ".bin")
# What from_pretrained reads from a folder: config, weights, tokenizer (json, txt vocabularies, sentencepiece
# models), preprocessor and processor configs, chat templates, remote code.
_CHECKPOINT_SUFFIXES = (".json", ".txt", ".model", ".safetensors", ".bin", ".jinja", ".tiktoken", ".py")
# transformers 4.56 renamed from_pretrained's torch_dtype to dtype.
_DTYPE_KW = "dtype" if Version(transformers.__version__) >= Version("4.56") else "torch_dtype"
PROBE_TIMEOUT_S = 3.0


class ModelLoadError(OmniEQAError):
    """A checkpoint that cannot be loaded; the message says which and what to do."""


def _offline_requested() -> bool:
    return any(os.environ.get(name, "").upper() in ("1", "ON", "YES", "TRUE")
               for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE"))


def _endpoint() -> str:
    from huggingface_hub import constants

    return (os.environ.get("HF_ENDPOINT") or constants.ENDPOINT).rstrip("/")


def _hub_unreachable(repo_id: str) -> str | None:
    """Why the hub cannot serve `repo_id` (offline mode, a connection error), or None when it answers."""
    if _offline_requested():
        return "offline mode is set (HF_HUB_OFFLINE or TRANSFORMERS_OFFLINE)"
    return _probe(_endpoint(), repo_id)


@functools.lru_cache(maxsize=64)
def _probe(endpoint: str, repo_id: str) -> str | None:
    """One metadata request with a short timeout and no retries, once per process (a model loads its weights,
    tokenizer and processor). An HTTP error (gated, not found) is an answer: transformers then says what it is."""
    from huggingface_hub import get_hf_file_metadata, hf_hub_url
    from huggingface_hub.errors import HfHubHTTPError

    try:
        get_hf_file_metadata(hf_hub_url(repo_id, "config.json", endpoint=endpoint), timeout=PROBE_TIMEOUT_S,
                             endpoint=endpoint)
    except HfHubHTTPError:
        return None
    except Exception as exc:  # connection refused, DNS, timeout, offline mode of the hub library
        return f"{endpoint} cannot be reached ({type(exc).__name__}: {exc})"
    return None


def _cached_file(repo_id: str, filename: str = "config.json") -> str | None:
    from huggingface_hub import try_to_load_from_cache

    try:
        cached = try_to_load_from_cache(repo_id, filename)
    except Exception:  # an id the hub library rejects has nothing cached
        return None
    return cached if isinstance(cached, str) else None


def _hub_kwargs(cls, source: str) -> dict:
    """from_pretrained's keywords for hub id `source`: none when the hub answers; local_files_only when it does not
    and the checkpoint is cached; a ModelLoadError when it is neither."""
    why = _hub_unreachable(source)
    if why is None:
        return {}
    if _cached_file(source) is not None:
        return {"local_files_only": True}
    from huggingface_hub import constants

    raise ModelLoadError(f"cannot load {cls.__name__} from hub id {source!r}: it is not in the local Hugging Face "
                         f"cache ({constants.HF_HUB_CACHE}) and {why}. Download it on a connected machine "
                         f"(`hf download {source}`, then copy the cache or set HF_HOME), or pass a local "
                         "checkpoint folder (save_pretrained)")


def load_pretrained(cls, source: str, dtype=None, **kwargs):
    """`cls.from_pretrained(source)` with an error that names the source and the likely fix. A checkpoint's
    tensors are work: the cycle collector that start-up paused is on again first (`collector`)."""
    work_begins()
    if dtype is not None:
        kwargs[_DTYPE_KW] = dtype
    if not Path(source).exists():
        if looks_like_path(source):
            raise ModelLoadError(f"cannot load {cls.__name__}: checkpoint folder {source!r} does not exist")
        kwargs = {**_hub_kwargs(cls, source), **kwargs}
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
                "machine (`hf download " + source + "`) or pass a local folder (there is no folder of that name)")
        raise ModelLoadError(f"cannot load {cls.__name__} from {where} {source!r}: {hint} ({exc})") from None


def _folder_hashes(folder: Path, suffixes: tuple[str, ...] | None = None) -> dict[str, str]:
    """{file name: content hash} of a folder's visible top-level files (those with `suffixes`, if given)."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and (suffixes is None or p.suffix in suffixes))
    return dict(zip((p.name for p in files), HashLedger().hashes(files)))


def checkpoint_identity(source: str, commit: str | None = None) -> dict:
    """What identifies the checkpoint a source loads, for cache keys.

    Local folders: the content hash of every file from_pretrained reads (config, weights, tokenizer, preprocessor;
    weights are re-read only when `omnieqa.store.hashes` cannot vouch for a recorded hash). Hub ids: the id and the
    commit, `commit` if the loaded config told it (`config._commit_hash`), else the local cache's ref or its only
    snapshot; a ModelLoadError when no commit can be told (never a key shared by different revisions).
    """
    folder = Path(source)
    if folder.is_dir():
        return {"folder": _folder_hashes(folder, _CHECKPOINT_SUFFIXES)}
    return {"hub": source, "commit": commit or _cached_commit(source)}


def adapter_identity(adapter: str | None) -> dict | None:
    """{file name: content hash} of a LoRA adapter folder, or None without one."""
    return _folder_hashes(Path(adapter)) if adapter else None


def fingerprint_of(source: str, commit: str | None = None) -> str:
    """A short hash of `checkpoint_identity`."""
    return description_key(checkpoint_identity(source, commit))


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


def _cached_commit(repo_id: str) -> str:
    """The commit of a cached hub checkpoint: the snapshot its ref points to, else its only snapshot."""
    from huggingface_hub import constants

    cached = _cached_file(repo_id)
    if cached is not None:
        return Path(cached).parent.name
    snapshots = Path(constants.HF_HUB_CACHE) / f"models--{repo_id.replace('/', '--')}" / "snapshots"
    found = sorted(p.name for p in snapshots.iterdir() if p.is_dir()) if snapshots.is_dir() else []
    if len(found) == 1:
        return found[0]
    raise ModelLoadError(f"cannot tell which revision of hub id {repo_id!r} was loaded: "
                         + (f"the cache holds {len(found)} snapshots ({', '.join(found)}) and no ref"
                            if found else f"nothing is cached under {snapshots.parent}")
                         + "; download it again (`hf download " + repo_id + "`) or pass a local folder")
