"""The service's state: one loaded relevance model, the episodes, the background encoder and the questions.

Consistency rule: the encoder builds a memory snapshot (the first n stored frames of an episode, every one
encoded, the memory opened and its scoring features prepared) aside, then publishes it in one assignment; a
question takes the published snapshot when it starts. So a question sees exactly the frames of the last snapshot
published before it started: every frame that `GET /episodes/{id}` reported as encoded before the question was
sent, and none that was not yet encoded. Its reply names that count as `frames`.

Publishing costs the new frames only: the snapshot's memory is the last one's, extended (`EpisodeMemory.extended`:
the new frames hashed, encoded and written, their rows appended to buffers the two share, so the last snapshot
keeps exactly its own views). Encoding and questions run at the same time and share no lock (the vision side
encodes while the text side scores; the memory's lineage lock is held only to append rows), so a question never
waits for a batch; questions are scored one at a time (a tokenizer is not safe to share between threads).
"""

from __future__ import annotations

import logging
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import MethodConfig, load_method
from ..errors import OmniEQAError
from ..memory import EpisodeMemory
from ..residency import MemoryBudget
from ..store import default_cache_dir
from ..pipeline import MemoryPool, Pipeline, SelectionResult
from ..views import CandidateView
from .store import (Conflict, EpisodeStore, NotFound, Snapshot, Upload, check_id, check_timestamp, inside,
                    remove_orphan_writes)

log = logging.getLogger("omnieqa.service")


@dataclass(frozen=True)
class ServeConfig:
    """What `omnieqa serve` was started with."""

    model: str = "lite"
    method: str = "ours"
    face_size: int | None = None
    cache: Path = field(default_factory=default_cache_dir)
    data: tuple[Path, ...] = ()           # folders whose episodes may be opened by path, besides the cache
    answerer: str | None = None
    base_url: str | None = None
    device: str | None = None
    batch_frames: int = 8                 # frames encoded per published snapshot
    open_memories: int = 16               # memories kept open (about one per live episode)
    own_method: MethodConfig | None = None  # a user's own preset (serve --config), asked for by its name (`method`)
    budget: MemoryBudget = MemoryBudget()  # where the memories' states are kept (`omnieqa.residency`)


class SharedPool(MemoryPool):
    """A MemoryPool that the encoder thread and request threads share: the dict is locked, a build is not (the
    encoder's builds take seconds, and questions must not wait for them)."""

    def __init__(self, size: int):
        super().__init__(size)
        self._lock = threading.Lock()

    def get(self, key: tuple, build) -> EpisodeMemory:
        with self._lock:
            if key in self._open:
                return super().get(key, build)
        memory = build()
        with self._lock:
            return super().get(key, lambda: memory)


class Service:
    """Episodes by id, their encoder thread, and select/ask over published snapshots."""

    def __init__(self, config: ServeConfig, model=None, answerer=None):
        from ..models import load_model

        self.config = config
        self.cache = Path(config.cache).resolve()
        self.roots = [self.cache, *(Path(d).resolve() for d in config.data)]
        self.episodes_dir = self.cache / "service" / "episodes"
        self.episodes_dir.mkdir(parents=True, exist_ok=True)
        remove_orphan_writes(self.episodes_dir)  # what a killed server was writing
        self.default = self.method_config(config.method)  # an unknown method fails before the model loads
        self.model = model if model is not None else load_model(config.model, device=config.device)
        self.answerer = answerer
        self.question_lock = threading.Lock()  # one question scored at a time
        self.answer_lock = threading.Lock()   # a local VLM is not safe to share between threads
        self._registry_lock = threading.Lock()
        self._pool = SharedPool(config.open_memories)
        self._pipelines: dict[str, Pipeline] = {}
        self.stores: dict[str, EpisodeStore] = {}
        for root in sorted(self.episodes_dir.iterdir()):
            if (root / "episode.json").is_file():
                try:
                    self.stores[root.name] = EpisodeStore.open(root, self.cache)
                except OmniEQAError as exc:  # e.g. an opened folder deleted since: the others are still served
                    log.error("episode %s is not served: %s", root.name, exc)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.encode_seconds_per_frame: float | None = None
        self._thread = threading.Thread(target=self._encode_forever, name="omnieqa-encoder", daemon=True)

    # --- life cycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        self._wake.set()  # resume frames stored but not encoded before a restart

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30)

    # --- episodes ---------------------------------------------------------------------------------------------
    def store(self, episode_id: str, create: bool = False) -> EpisodeStore:
        check_id(episode_id)
        with self._registry_lock:
            if episode_id not in self.stores:
                if not create:
                    raise NotFound(f"no episode {episode_id!r}; upload a frame to create it, or open a folder")
                self.stores[episode_id] = EpisodeStore.create(self.episodes_dir / episode_id)
            return self.stores[episode_id]

    def open_folder(self, path: str, episode_id: str | None = None) -> EpisodeStore:
        """Serve an episode folder (either on-disk layout) or a recording (a video file, a ROS bag: its frames
        extracted into the cache) found inside the cache or a --data folder; the id defaults to its name (a
        file's without its suffix)."""
        folder = inside(path, self.roots)
        episode_id = check_id(episode_id or (folder.stem if folder.is_file() else folder.name))
        with self._registry_lock:
            existing = self.stores.get(episode_id)
            if existing is not None:
                if existing.source != folder:
                    raise Conflict(f"episode id {episode_id!r} is taken (by {existing.source or 'a stream'}); "
                                   "pass another id")
                return existing
            store = EpisodeStore.create(self.episodes_dir / episode_id, source=folder, cache=self.cache)
            self.stores[episode_id] = store
        self._wake.set()
        return store

    def add_frame(self, episode_id: str, data: bytes, pose=None, timestamp=None) -> dict:
        """Store a frame (durably) and queue it for encoding; the reply of POST /episodes/{id}/frames. Everything
        is checked before a new episode is created, so a refused upload leaves no trace."""
        existing = self.stores.get(check_id(episode_id))
        if existing is not None:
            existing.check_writable()
        check_timestamp(timestamp)
        upload = Upload.stage(self.episodes_dir, data)
        try:
            store = self.store(episode_id, create=True)
            frame = store.add(upload, pose, timestamp)
        finally:
            upload.discard()
        self._wake.set()
        ahead = sum(len(s.frames) - s.encoded for s in list(self.stores.values()))
        rate = self.encode_seconds_per_frame
        return {"episode": store.id, "index": frame.index, "stored": True, "frames_stored": len(store.frames),
                "frames_encoded": store.encoded,
                "searchable_when": f"GET /episodes/{store.id} reports frames_encoded > {frame.index}",
                "eta_seconds": None if rate is None else round(ahead * rate, 3)}

    # --- the encoder ------------------------------------------------------------------------------------------
    def _encode_forever(self) -> None:
        while not self._stop.is_set():
            if not self.encode_step():
                self._wake.wait(timeout=1.0)
                self._wake.clear()

    def encode_step(self) -> bool:
        """Encode the next batch of one episode with stored-but-unencoded frames and publish its snapshot;
        False when there is nothing to do. Episodes take turns: the one encoded least recently goes first."""
        waiting = [s for s in list(self.stores.values()) if s.error is None and len(s.frames) > s.encoded]
        if not waiting:
            return False
        store = min(waiting, key=lambda s: s.last_encoded)
        store.last_encoded = time.monotonic()
        published = store.encoded
        n = min(len(store.frames), max(published + self.config.batch_frames, store.resume_from))
        episode = store.episode(n)
        pipeline = self.pipeline(self.default)
        start = time.perf_counter()
        try:
            # the last snapshot's memory grows by the new frames only, while questions use it
            memory = pipeline.memory(episode, base=store.snapshot and store.snapshot.memory)
            memory.scoring_features()  # prepared now (the new rows only), so the next question pays its own part
            store.publish(Snapshot(episode, memory.disk_bytes(), memory))
        except OmniEQAError as exc:  # a frame that cannot be encoded: reported by GET, not retried forever
            store.error = str(exc)
            return True
        except Exception as exc:  # a bug: logged with its traceback, and the encoder goes on with other episodes
            log.exception("encoding episode %s failed", store.id)
            store.error = f"internal error: {exc.__class__.__name__}: {exc}"
            return True
        if n > published:
            self.encode_seconds_per_frame = (time.perf_counter() - start) / (n - published)
        return True

    # --- questions --------------------------------------------------------------------------------------------
    def method_config(self, method: str, k: int | None = None, gamma: float | None = None,
                      tau: float | None = None) -> MethodConfig:
        """A method spec (a preset or a variant) as `omnieqa select --method M --model <served model> --face-size
        <served>` builds it."""
        own = self.config.own_method
        preset = own if own is not None and method == own.name else load_method(method)
        return preset.override(model=self.config.model if preset.model else None, k=k, gamma=gamma, tau=tau,
                               face_size=self.config.face_size)

    def pipeline(self, config: MethodConfig) -> Pipeline:
        key = config.model_dump_json()
        if key not in self._pipelines:
            with warnings.catch_warnings(record=True) as caught:  # said once in the log, not on every request
                warnings.simplefilter("always")
                self._pipelines[key] = Pipeline(config, model=self.model if config.model else None,
                                                cache_dir=self.cache, show_progress=False, memories=self._pool,
                                                budget=self.config.budget)
            for warning in caught:
                log.warning("%s", warning.message)
        return self._pipelines[key]

    def select(self, episode_id: str, question: str, method: str | None = None, k: int | None = None,
               gamma: float | None = None, tau: float | None = None):
        """(pipeline, snapshot episode, SelectionResult) over the latest published snapshot."""
        store = self.store(episode_id)
        config = self.method_config(method or self.config.method, k, gamma, tau)
        snapshot = store.snapshot  # read once: the encoder may publish the next one meanwhile
        if snapshot is None:
            raise Conflict(f"episode {episode_id} has no encoded frame yet ({len(store.frames)} stored); "
                           f"ask again when GET /episodes/{episode_id} reports frames_encoded > 0")
        pipeline = self.pipeline(config)
        with self.question_lock:
            # the snapshot's own memory, when the pool let it go and the method's settings are the snapshot's: an
            # O(1) reopen instead of reading every frame again (`build_memory`'s base with no new frames)
            pipeline.memory(snapshot.episode, base=snapshot.memory)
            result = pipeline.select(snapshot.episode, question)
        return pipeline, snapshot.episode, result

    def ask(self, episode_id: str, question: str, **options):
        """select, then the answer from the selected views: (episode, result, Answer)."""
        if self.answerer is None:
            raise Conflict("this server was started without --answerer; use /select, or restart it with one")
        pipeline, episode, result = self.select(episode_id, question, **options)
        pixels = pipeline.materialize(episode, result)
        with self.answer_lock:
            reply = self.answerer.answer(result.question, pixels)
        result.seconds["answer"] = reply.seconds
        return episode, result, reply

    def view_pixels(self, store: EpisodeStore, view: CandidateView) -> np.ndarray:
        """A view of the episode (a candidate or a refined one) as the default method's answerer gets it."""
        return self.pipeline(self.default).view_pixels(store.episode(), [view])[0]


def selection_json(result: SelectionResult, episode_id: str, frames: int, scores: bool = False) -> dict:
    """`omnieqa select --json`'s object plus the frame count it used and each selected view's image URLs."""
    out = result.to_json(candidates=scores)
    for row in out["selected"]:
        row["image"] = f"/episodes/{episode_id}/views/{row['view']}.png"
        row["where"] = f"/episodes/{episode_id}/where/{row['view']}.png"
    return {"episode": episode_id, "frames": frames, **out}
