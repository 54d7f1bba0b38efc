"""Encoding a memory's frames: their views projected, encoded in batches of frames and split back per frame."""

from __future__ import annotations

from typing import Sequence

from .episode import Episode, Frame
from .memory_settings import ProjectionSettings, frame_views
from .models.base import Features, RelevanceModel
from .progress import progress_bar
from .store.frames import FrameStore
from .views import materialize


def batched_frames(frames: Sequence[Frame], size: int):
    for start in range(0, len(frames), size):
        yield list(frames[start:start + size])


def encode_frames(model: RelevanceModel, episode: Episode, frames: Sequence[Frame], settings: ProjectionSettings,
                  keys: Sequence[str]) -> list[Features]:
    """Encode the views of `frames` in one batch; split back per frame, keeping the features named by `keys`."""
    views = [v for f in frames for v in frame_views(f, settings)]
    encoded = model.encode(materialize(episode, views, settings.face_size or 0, settings.interpolation,
                                       settings.decode_fov))
    return split_per_frame(encoded, len(frames), keys)


def split_per_frame(encoded: Features, n_frames: int, keys: Sequence[str]) -> list[Features]:
    """Features of a batch of `n_frames` frames' views (frame by frame, equally many each) split back per frame,
    keeping the features named by `keys`."""
    per_frame = next(iter(encoded.values())).shape[0] // n_frames
    return [{k: encoded[k][i * per_frame:(i + 1) * per_frame].clone() for k in keys} for i in range(n_frames)]


def encode_missing(episode: Episode, model: RelevanceModel, settings: ProjectionSettings, keys: Sequence[str],
                   store: FrameStore, key: str, todo: Sequence[tuple[Frame, str]], batch_frames: int,
                   show_progress: bool, into: dict[str, Features] | None = None) -> None:
    """Encode the frames of `todo` ((frame, hash)), each distinct content once, `batch_frames` at a time, and
    store their features named by `keys` under settings key `key`; they also go `into` a dict by hash when one
    is given (an append keeps them)."""
    unique = list({h: f for f, h in todo}.items())  # identical frames are encoded once
    chunks = list(batched_frames([f for _, f in unique], batch_frames))
    hash_of = {id(f): h for h, f in unique}
    for chunk in progress_bar(chunks, len(chunks), f"encoding {len(unique)} frames ({model.spec})",
                              enabled=show_progress):
        for frame, features in zip(chunk, encode_frames(model, episode, chunk, settings, keys)):
            store.write(hash_of[id(frame)], features, key)
            if into is not None:
                into[hash_of[id(frame)]] = features
