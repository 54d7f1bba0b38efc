"""Episodic memory: the question-independent features of an episode's candidate views, computed once, kept on disk.

A memory is one settings key's folder of the cache (its files and their guarantees are `omnieqa.store`'s: frame
files in `store.frames`, refined views in `store.views`, settings and manifests in `store.manifests`). The
settings key hashes the model's description (`RelevanceModel.describe`: weights and adapter by content or hub
commit, the dtype and device type it encodes with, its feature-format version), the projection settings and what
is kept; a frame is known by its file content's hash, re-read unless `store.hashes`' rule shows the file cannot
have changed since the manifest recorded it. So a changed frame re-encodes that frame only, added frames encode
only the new ones, and a changed model, adapter, dtype, device type or face size uses another key, i.e. rebuilds.
A killed build resumes from the frames already written; a corrupt frame file is re-encoded when read. With
keep="embeddings" (a disk budget) the heavy `state_keys` of the model (BLIP-2's vision states, about 1.9 MB per
view in fp16) are not stored and are recomputed from the frames when a question needs them.

An open memory grows: `extended(episode)` (or `build_memory(..., base=memory)`) hashes, encodes and writes only
the frames after its own, appends their hash records to the manifest's journal (`store.manifests`), and appends
their features and prepared scoring features to buffers it shares with the longer memory (`omnieqa.growth`), so
each memory keeps seeing exactly its own first views.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Sequence

import numpy as np

from .checks import check_choice
from .episode import Episode, Frame
from .errors import EpisodeError, ParameterError, resumable
from .growth import GrowingFeatures, Lineage, PartedRows
from .memory_encode import batched_frames, encode_frames, encode_missing, split_per_frame
from .memory_settings import (MemoryNotFoundError, ProjectionSettings, frame_record, frame_views, missing_memory,
                              settings_key, write_records)
from .models.base import Features, RelevanceModel, Scores, concat_features, description_key
from .probe_rows import ProbeRows
from .progress import progress_bar
from .residency import MemoryBudget, joined, next_level, state_bytes_per_view
from .store import default_cache_dir, hash_recorded
from .store.frames import FORMAT, FrameStore
from .store.manifests import append_records, episode_id, known_hashes, manifest_path
from .store.views import ViewStore
from .views import CandidateView, candidate_views, materialize

__all__ = ["EpisodeMemory", "KEEPS", "Keep", "MemoryNotFoundError", "ProjectionSettings", "build_memory",
           "settings_key", "split_per_frame"]

Keep = Literal["all", "embeddings"]
KEEPS: tuple[str, ...] = ("all", "embeddings")


@dataclass
class EpisodeMemory:
    """A built memory: the candidate views of an episode and their stored features."""

    episode: Episode
    model: RelevanceModel
    settings: ProjectionSettings
    keep: Keep
    key: str
    root: Path
    views: list[CandidateView]
    frame_hashes: list[str]
    budget: MemoryBudget = MemoryBudget()

    def __post_init__(self):
        self._features: Features | None = None
        self._prepared: Features | None = None
        self._embeddings: np.ndarray | None = None
        self.probes = ProbeRows()  # refinement's probed views outside the layout, prepared (`omnieqa.probe_rows`)
        self._views: OrderedDict[str, Features] = OrderedDict()  # view store reads by name, latest last
        self._views_bytes = 0
        self._view_store: ViewStore | None = None
        self._hash_of: dict[int, str] | None = None
        self._lineage = Lineage(len(self.episode.frames))

    @property
    def view_ids(self) -> list[str]:
        return [v.id for v in self.views]

    @property
    def content_key(self) -> str:
        """Identifies these exact views under these settings: the settings key and every frame's hash, in order
        (the same episode in another observation setting has another content key)."""
        return hashlib.sha256(":".join([self.key, *self.frame_hashes]).encode()).hexdigest()[:24]

    def score_key(self, shortlist: int | None = None) -> str:
        """Identifies the scores of these views: the content key and what affects scoring only (e.g. BLIP-2's
        matmul precision, a shortlist), from the same model description as the settings key."""
        scoring = self.model.describe().get("scoring")
        if shortlist is not None and shortlist < len(self.views):  # a longer one scores as none does
            scoring = {**(scoring or {}), "shortlist": shortlist}
        return description_key({"content": self.content_key, "scoring": scoring})

    @property
    def stored_keys(self) -> tuple[str, ...]:
        return _stored_keys(self.model, self.keep)

    def features(self) -> Features:
        """All stored features, concatenated in view order (read once, checksums verified; a corrupt frame file
        is re-encoded), or the first rows of the buffers a shorter memory loaded and `extended` grew."""
        if self._features is None:
            self._features = self._shared("features", self._read_features)
        return self._features

    def _shared(self, name: str, load) -> Features:
        """The lineage's `name` buffers' first rows when this memory is its tip and they are loaded; else
        `load()`, which becomes the lineage's buffers when this memory is the tip."""
        n, lineage = len(self.views), self._lineage
        with lineage.lock:
            tip = lineage.frames == len(self.episode.frames)
            if tip and getattr(lineage, name) is not None:
                return getattr(lineage, name).first(n)
        loaded = load()
        with lineage.lock:  # an append meanwhile made another memory the tip: then these rows stay this one's own
            if lineage.frames == len(self.episode.frames) and getattr(lineage, name) is None:
                setattr(lineage, name, GrowingFeatures(loaded))
        return dict(loaded)

    def _read_features(self) -> Features:
        """Every frame's stored features joined; the state keys memory-mapped (`omnieqa.residency`) when the
        budget puts them there, which is decided here, from the first frame, for the lineage."""
        store = FrameStore(self.root)
        first = self._frame_features(store, self.episode.frames[0], self.frame_hashes[0], mapped=True)
        state_bytes = state_bytes_per_view(first, self.model.state_keys) * len(self.views)
        mapped = self._level(state_bytes, files_to_map=lambda before: len(self.frame_hashes) - 1) == "mapped"
        parts = [first if i == 0 else self._frame_features(store, frame, frame_hash, mapped)
                 for i, (frame, frame_hash) in enumerate(zip(self.episode.frames, self.frame_hashes))]
        return joined(parts, self._mapped_keys() if mapped else ())

    def _frame_features(self, store: FrameStore, frame: Frame, frame_hash: str, mapped: bool) -> Features:
        """A frame's stored features, read (or mapped), or encoded and stored again when unreadable."""
        part = (store.map if mapped else store.read)(frame_hash, self.key, self.stored_keys)
        if part is None:
            part = encode_frames(self.model, self.episode, [frame], self.settings, self.stored_keys)[0]
            store.write(frame_hash, part, self.key)
            part = store.map(frame_hash, self.key, self.stored_keys) if mapped else part
        return part

    def _mapped_keys(self) -> tuple[str, ...]:
        return tuple(k for k in self.model.state_keys if k in self.stored_keys)

    def _level(self, state_bytes: int, lineage: Lineage | None = None,
               files_to_map: Callable[[str | None], int] | None = None) -> str:
        """The level (`omnieqa.residency.next_level`) of this memory's lineage (or `lineage`) for states of
        `state_bytes` in all: decided on first use, and only ever lowered (an append past the budget)."""
        lineage = lineage or self._lineage
        with lineage.lock:
            lineage.level = next_level(lineage.level, self.budget, state_bytes, getattr(self.model, "device", "cpu"),
                                       files_to_map)
            return lineage.level

    def embeddings(self) -> np.ndarray:
        """(N, D) L2-normalised view embeddings, read-only: computed once per memory object from its own
        `features()` (every question needs them; an extended memory is another object, with its own rows)."""
        if self._embeddings is None:
            embedded = self.model.embed(self.features())
            embedded.setflags(write=False)  # one array for every question and thread
            self._embeddings = embedded
        return self._embeddings

    def scoring_features(self) -> Features:
        """Features for `score`: the model's `prepare` of them (on its device), the state keys where the budget
        puts them (`omnieqa.residency`), recomputed if the disk budget dropped them. Kept for the life of this
        object, so every later question costs only the question-dependent part."""
        if self._prepared is None:
            features = self.features()
            prepared = self._shared("prepared", lambda: self._prepare(self.episode, self.episode.frames, features,
                                                                      len(self.views)))
            # the states are placed by the prepared buffers only on the device; else they are the features' own
            self._prepared = {**{k: features[k] for k in self.model.state_keys if k in features}, **prepared}
        return self._prepared

    def _prepare(self, episode: Episode, frames: Sequence[Frame], features: Features, rows: int,
                 lineage: Lineage | None = None) -> Features:
        """`model.prepare` of the stored features of `frames` (per view, so the prepared rows of appended frames
        are those a build over all of them gives), of the memory of `rows` views in all. The state keys go with
        them only to the device; those the disk budget dropped are encoded again, kept here, and must fit in RAM."""
        light = {k: v for k, v in features.items() if k not in self.model.state_keys}
        missing = tuple(k for k in self.model.state_keys if k not in features)
        states = {k: features[k] for k in self.model.state_keys if k in features}
        if missing:
            parts = [part for chunk in batched_frames(frames, 8)
                     for part in encode_frames(self.model, episode, chunk, self.settings, missing)]
            states.update(concat_features(parts))
            if self._level(state_bytes_per_view(states, missing) * rows, lineage) == "mapped":
                raise ParameterError(f"the memory of {self.episode.root} keeps no {', '.join(missing)} on disk "
                                     f"(--keep embeddings) and {rows} views' do not fit --ram-budget: ingest "
                                     "with --keep all, or raise --ram-budget")
        on_device = (lineage or self._lineage).level == "device"
        prepared = self.model.prepare({**light, **states} if on_device else light)
        return prepared if on_device or not missing else {**prepared, **states}

    def extended(self, episode: Episode, batch_frames: int = 8) -> "EpisodeMemory":
        """The memory of `episode`, whose first frames are this memory's (the same files, in order): only the
        frames after them are hashed, encoded (`batch_frames` at a time) and written, their hash records appended
        to the manifest's journal, and their features appended to the buffers this memory has loaded (see the
        module docstring). This memory is unchanged: it still holds exactly its own views."""
        _check_extends(self, episode)
        frames = episode.frames[len(self.episode.frames):]
        if not frames:  # the same frames: this very memory
            return self
        records = [hash_recorded(f.path) for f in frames]
        hashes = [r["hash"] for r in records]
        store = FrameStore(self.root)
        parts = {h: part for h, part in ((h, store.read(h, self.key, self.stored_keys)) for h in dict.fromkeys(hashes)
                                         if store.looks_complete(h, self.key)) if part is not None}
        todo = [(f, h) for f, h in zip(frames, hashes) if h not in parts]
        encode_missing(episode, self.model, self.settings, self.stored_keys, store, self.key, todo, batch_frames,
                       False, into=parts)
        views = self.views + [v for f in frames for v in frame_views(f, self.settings)]
        memory = EpisodeMemory(episode, self.model, self.settings, self.keep, self.key, self.root, views,
                               self.frame_hashes + hashes, self.budget)
        memory._lineage = self._grown_lineage(episode, frames, hashes, parts, store)
        append_records(manifest_path(self.root, episode_id(episode.name, episode.root)), self.key,
                       [frame_record(f, r) for f, r in zip(frames, records)])
        return memory

    def _grown_lineage(self, episode: Episode, frames: Sequence[Frame], hashes: Sequence[str],
                       parts: dict[str, Features], store: FrameStore) -> Lineage:
        """This memory's lineage (a fork of it when this memory is not its tip) grown by `frames`; its state
        features placed lower first when the new size no longer fits where they are (`omnieqa.residency`)."""
        n = len(self.episode.frames)
        with self._lineage.lock:
            lineage = self._lineage if self._lineage.frames == n else self._lineage.fork(n, len(self.views))
            new = concat_features([parts[h] for h in hashes])
            rows = len(self.views) + next(iter(new.values())).shape[0]
            if lineage.features is not None:
                new = self._placed(lineage, new, hashes, store)
                lineage.features.append(new)
            if lineage.prepared is not None:
                lineage.prepared.append(self._prepare(episode, frames, new, rows, lineage))
            if lineage.disk_bytes is not None:
                lineage.count_bytes(hashes, [lambda h=h: store.path(h).stat().st_size for h in hashes])
            lineage.frames += len(frames)
        return lineage

    def _placed(self, lineage: Lineage, new: Features, hashes: Sequence[str], store: FrameStore) -> Features:
        """`new` rows' features as the lineage keeps them after lowering its level if they do not fit: mapped
        states are the new frames' mapped files; states leaving the device leave the prepared buffers, whose
        memories keep their own."""
        before = lineage.level
        rows = lineage.features.length + next(iter(new.values())).shape[0]
        state_bytes = state_bytes_per_view(new, self.model.state_keys) * rows
        level = self._level(state_bytes, lineage, lambda before: len(hashes) + (
            len(self.frame_hashes) if before != "mapped" else 0))
        if before == "device" and level != "device" and lineage.prepared is not None:
            for key in self._mapped_keys():
                lineage.prepared.drop(key)
        if level != "mapped":
            return new
        if before != "mapped":  # every frame's states mapped once, O(frames), then only new frames'
            tip = [store.map(h, self.key, self.stored_keys) for h in self.frame_hashes]
            for key in self._mapped_keys():
                lineage.features.replace(key, PartedRows([part[key] for part in tip]))
        mapped = [store.map(h, self.key, self.stored_keys) for h in hashes]
        return {**new, **{k: PartedRows([part[k] for part in mapped]) for k in self._mapped_keys()}}

    def score(self, questions: str | Sequence[str], shortlist: int | None = None) -> Scores:
        """(Q, N) relevance of every candidate view to each question; with a `shortlist` (BLIP-2), ITM on each
        question's `shortlist` views of highest ITC similarity only (`Blip2Relevance.score`)."""
        questions = [questions] if isinstance(questions, str) else list(questions)
        if shortlist is None:
            return self.model.score(self.scoring_features(), questions)
        return self.model.score(self.scoring_features(), questions, shortlist=shortlist)

    def view_features(self, views: Sequence[CandidateView]) -> Features:
        """All features (`model.feature_keys`) of views of this episode's frames that need not be in the layout
        (refined views), in the given order. Each is taken from RAM (`_keep_view`), read from the memory's view
        store (`store.views`), or encoded and stored there when missing (what the disk budget keeps, as
        for layout views), at the memory's face size, interpolation and decoding resolution. Views are known by
        content (frame hash and view name), so identical frames share their views."""
        if self._hash_of is None:
            self._hash_of = dict(zip((f.index for f in self.episode.frames), self.frame_hashes))
        name = {v: f"{self._hash_of[v.frame]}-{v.face}" for v in views}
        wanted = set(self.model.feature_keys)
        found: dict[str, Features] = {n: self._views[n] for n in name.values() if n in self._views}
        stored = self.view_store.read([n for n in dict.fromkeys(name.values()) if n not in found])
        found.update((n, part) for n, part in stored.items() if set(part) == wanted)
        todo: dict[str, CandidateView] = {}
        for view in views:
            if name[view] not in found:
                todo.setdefault(name[view], view)
        if todo:
            pixels = materialize(self.episode, todo.values(), self.settings.face_size, self.settings.interpolation,
                                 self.settings.decode_fov)
            encoded = self.model.encode(pixels)
            for i, n in enumerate(todo):
                found[n] = {k: encoded[k][i:i + 1].clone() for k in self.model.feature_keys}
            # a view stored without the state keys the disk budget drops is encoded again, but not stored again
            self.view_store.write([(n, {k: found[n][k] for k in self.stored_keys}) for n in todo if n not in stored])
        for n, part in found.items():
            self._keep_view(n, part)
        return concat_features([found[name[v]] for v in views])

    @property
    def view_store(self) -> ViewStore:
        if self._view_store is None:
            self._view_store = ViewStore(self.root / "views", self.key)
        return self._view_store

    def _keep_view(self, name: str, part: Features, budget: int = 256 << 20) -> None:
        """Keep a view's features in RAM (the latest used, up to `budget` bytes: BLIP-2's vision states are
        1.9 MB a view), so questions that probe the same views read nothing."""
        if name in self._views:
            self._views.move_to_end(name)
            return
        self._views[name] = part
        self._views_bytes += sum(t.nbytes for t in part.values())
        while self._views_bytes > budget and len(self._views) > 1:
            _, dropped = self._views.popitem(last=False)
            self._views_bytes -= sum(t.nbytes for t in dropped.values())

    def missing(self) -> list[tuple[Frame, str]]:
        """(frame, hash) of the frames whose file is missing or incomplete (what an engine has to encode)."""
        store = FrameStore(self.root)
        return [(f, h) for f, h in zip(self.episode.frames, self.frame_hashes)
                if not store.looks_complete(h, self.key)]

    def disk_bytes(self) -> int:
        """Bytes of this memory's frame files (each distinct file once); counted once per lineage, then kept."""
        n, lineage = len(self.episode.frames), self._lineage
        with lineage.lock:
            if lineage.disk_bytes is not None:
                return lineage.disk_bytes[n]
            if lineage.frames == n:
                store = FrameStore(self.root)
                lineage.disk_bytes = [0]
                lineage.count_bytes(self.frame_hashes, [lambda h=h: store.path(h).stat().st_size
                                                        for h in self.frame_hashes])
                return lineage.disk_bytes[n]
        return FrameStore(self.root).disk_bytes(self.frame_hashes)


def _stored_keys(model: RelevanceModel, keep: Keep) -> tuple[str, ...]:
    keys = tuple(model.feature_keys)
    return keys if keep == "all" else tuple(k for k in keys if k not in model.state_keys)


def _check_extends(memory: EpisodeMemory, episode: Episode) -> None:
    """EpisodeError unless `episode` is `memory`'s episode with frames after its own (the same files first)."""
    mine = memory.episode.frames
    same = (episode.root == memory.episode.root and episode.name == memory.episode.name
            and len(episode.frames) >= len(mine) and all(a is b or a.path == b.path
                                                         for a, b in zip(episode.frames, mine)))
    if not same:
        raise EpisodeError(episode.root, f"does not extend the memory of {memory.episode.root} "
                                         f"({len(mine)} frames): its first frames must be that memory's")


@resumable()  # what it wrote stays: a rerun encodes only the rest
def build_memory(episode: Episode, model: RelevanceModel, cache_dir: str | Path | None = None,
                 settings: ProjectionSettings = ProjectionSettings(), keep: Keep = "all", batch_frames: int = 8,
                 show_progress: bool = True, must_exist: bool = False, encode: bool = True,
                 base: EpisodeMemory | None = None, budget: MemoryBudget = MemoryBudget()) -> EpisodeMemory:
    """Build (or update, or simply open) the memory of an episode; see the module docstring.

    Frames are decoded, projected and encoded `batch_frames` at a time and written as they are done, so peak RAM
    does not grow with the episode and a killed build resumes where it stopped. With `must_exist`, nothing is
    encoded: a memory missing any frame raises MemoryNotFoundError naming the memories that do exist. With
    `encode=False` the memory is opened but nothing is encoded or written: an engine (`omnieqa.engines`) encodes
    its `missing()` frames elsewhere, and a build after it writes the settings and the manifest. Those two are
    written only once every frame is there, so a failed build leaves no memory but the frames it finished.
    `base`: an open memory of the same settings and cache whose frames `episode` begins with: it is extended
    (`EpisodeMemory.extended`), so nothing of its own frames is read again. `budget`: where its state features
    may be kept while questions are scored (`omnieqa.residency`); an extended memory keeps its base's.
    """
    check_choice(keep, KEEPS, "keep")
    settings = settings.resolved(episode)
    if settings.candidates != "frames" and episode.kind != "equirect":
        raise EpisodeError(episode.root, f"frames are perspective; {settings.candidates} candidates need "
                                         "equirectangular frames (use candidates='frames')")
    cache = Path(cache_dir or default_cache_dir())
    key = settings_key(model, settings, keep)
    store = FrameStore(cache / key)
    if base is not None and base.key == key and base.root == store.root and encode and not must_exist:
        return base.extended(episode, batch_frames)
    manifest = manifest_path(store.root, episode_id(episode.name, episode.root))
    known = known_hashes(manifest, key)
    resolved = [str(f.path.resolve()) for f in episode.frames]
    records = [hash_recorded(f.path, known.get(r)) for f, r in
               zip(progress_bar(episode.frames, len(episode), "hashing frames", enabled=show_progress), resolved)]
    hashes = [r["hash"] for r in records]
    todo = [(f, h) for f, h in zip(episode.frames, hashes) if not store.looks_complete(h, key)]
    if must_exist and todo:
        raise missing_memory(episode, model, settings, keep, cache)
    memory = EpisodeMemory(episode, model, settings, keep, key, store.root,
                           candidate_views(episode, settings.candidates), hashes, budget)
    if encode:  # the records only once every frame is encoded: a failed build leaves its finished frames
        if todo:
            store.remove_orphans()  # a build killed mid-write, now resumed
            encode_missing(episode, model, settings, _stored_keys(model, keep), store, key, todo, batch_frames,
                           show_progress)
        write_records(memory, manifest, resolved, records)
    return memory
