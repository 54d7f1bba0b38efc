"""Every byte the project keeps, and how it is written so that nothing kept is ever torn, foreign or lost.

Layout of the cache folder (`store.cache.default_cache_dir`, or a command's --cache):

    <cache>/<settings key>/frames/<frame hash>.safetensors  a frame's candidate views' features    store.frames
    <cache>/<settings key>/views/views.sqlite               refined views, one row each           store.views
    <cache>/<settings key>/settings.json                    what the memory was built with        store.manifests
    <cache>/<settings key>/episodes/<episode id>.json       an episode's frames and their hashes  store.manifests
    <cache>/file-hashes.json                                trusted hashes of checkpoints         store.hashes
    <cache>/lite/, <cache>/scores/, <cache>/recordings/     lite's exports, evaluation scores, extracted frames
    <cache>/matplotlib/                                     matplotlib's font cache (unless $MPLCONFIGDIR is set)

The settings key hashes the relevance model's description, the projection settings and what is kept
(`memory.settings_key`); a frame hash is the blake2b-128 of the frame file's bytes. Every file is written through
`store.files` (a temporary name, fsync, rename), JSON Lines through `store.jsonl`.
"""

# Only the light modules are imported here: commands that must start fast import `omnieqa.store`, and frames and
# views import torch, so their classes are imported on first use.
from .._exports import lazy_getattr
from .cache import cache_scope, default_cache_dir
from .files import atomic_write, fsync_path, locked, new_figure, publish, remove_orphans, replacing, \
    replacing_folder, save_figure, scratch_folder, write_json, write_temp
from .hashes import HashLedger, file_hash, hash_recorded, trusted_hash
from .jsonl import append_jsonl, cut_torn_line, read_jsonl

_WHERE = {"FrameStore": ".frames", "ViewStore": ".views"}
__all__ = ["HashLedger", "append_jsonl", "atomic_write", "cache_scope", "cut_torn_line", "default_cache_dir",
           "file_hash", "fsync_path", "hash_recorded", "locked", "new_figure", "publish", "read_jsonl",
           "remove_orphans", "replacing", "replacing_folder", "save_figure", "scratch_folder", "trusted_hash",
           "write_json", "write_temp", *_WHERE]
__getattr__ = lazy_getattr(__name__, _WHERE)
