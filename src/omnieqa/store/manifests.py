"""A memory's records beside its frames: its settings, and each episode's manifest of frames and their hashes.

    <cache>/<settings key>/settings.json              model spec and description, projection settings, keep
    <cache>/<settings key>/episodes/<episode id>.json the manifest: frames in order with their hash records
    <cache>/<settings key>/episodes/<episode id>.jsonl its journal: records of frames appended since (JSONL)

Both are written (atomically) only once every frame of the build is stored, so a failed build leaves no memory
but the frames it finished. An append to an open memory (`EpisodeMemory.extended`) adds its frames' records to
the journal, O(new frames) bytes, after their files are stored; a build writes the whole manifest and then drops
the journal. A warm build, whose records are those on disk already, writes neither. The manifest's hash records
(`store.hashes`) let the next build trust a frame's hash instead of reading the frame again; a manifest that is
unreadable or of other settings is ignored.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Sequence

from .cache import default_cache_dir
from .files import write_json
from .jsonl import append_jsonl, read_jsonl
from .frames import FORMAT


def episode_id(name: str, root: Path) -> str:
    """The manifest's name of an episode: its name and a digest of where it lies."""
    where = hashlib.sha256(str(Path(root).resolve()).encode()).hexdigest()[:8]
    return f"{name}-{where}"


def manifest_path(memory_root: Path, episode: str) -> Path:
    """Where the manifest of the episode with `episode_id` `episode` lies in a memory."""
    return memory_root / "episodes" / f"{episode}.json"


def journal_path(manifest: Path) -> Path:
    """The journal of appended frames' records beside a manifest."""
    return manifest.with_suffix(".jsonl")


def known_hashes(path: Path, settings_key: str) -> dict[str, dict]:
    """Hash records of an earlier build by resolved frame path; {} when the manifest is missing, unreadable or of
    other settings (so everything is hashed anew). The journal's records, later, win; a torn one is skipped."""
    try:
        manifest = json.loads(path.read_text())
        if manifest.get("format") != FORMAT or manifest.get("settings_key") != settings_key:
            return {}
        frames = manifest["frames"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        frames = []
    journal = [r for r in read_jsonl(journal_path(path))
               if r.get("format") == FORMAT and r.get("settings_key") == settings_key]
    try:
        return {f["resolved"]: f for f in [*frames, *journal]}
    except (KeyError, TypeError):
        return {}


def append_records(path: Path, settings_key: str, frames: Sequence[dict]) -> None:
    """Append frames' records ({hash record, "index", "path", "resolved"}) to the journal of the manifest `path`,
    durably (each line names the format and settings key, so one copied from elsewhere is ignored)."""
    append_jsonl(journal_path(path), *({"format": FORMAT, "settings_key": settings_key, **f} for f in frames))


def write_settings(memory_root: Path, settings: dict) -> None:
    """settings.json of a memory: `settings` (model, description, projection, keep, ...) with the format."""
    write_json(memory_root / "settings.json", {"format": FORMAT, **settings}, indent=2, unless_same=True)


def write_manifest(path: Path, settings_key: str, episode: dict, frames: Sequence[dict], views: Sequence[str]) -> None:
    """An episode's manifest: `episode` ({"episode": name, "root": folder}), every frame's record ({hash record,
    "index", "path", "resolved"}) in order, and the candidate view ids."""
    write_json(path, {"format": FORMAT, "settings_key": settings_key, **episode, "frames": list(frames),
                      "views": list(views)}, indent=1, unless_same=True)
    journal_path(path).unlink(missing_ok=True)  # its records are in the manifest now


def existing_settings(episode: str, cache_dir: str | Path | None = None) -> list[dict]:
    """The settings.json of every memory in the cache that holds a manifest of the episode `episode` (an
    `episode_id`), complete or not."""
    found = []
    for manifest in sorted(Path(cache_dir or default_cache_dir()).glob(f"*/episodes/{episode}.json")):
        try:
            found.append(json.loads((manifest.parent.parent / "settings.json").read_text()))
        except (OSError, ValueError):
            continue
    return found
