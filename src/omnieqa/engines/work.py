"""The work every ingest engine does, cut into stages that can run apart: decode, project, encode, write.

A `FramePlan` says what an episode's memory still lacks (`memory.build_memory(..., encode=False)` opens the memory
and writes its manifest; `EpisodeMemory.missing()` lists the frames without a complete file). The frames to encode
are cut into chunks, the model's batches, the same way by every
engine: frame order within each episode, a frame shared by episodes (same content, same settings) only once, at
most `batch_frames` frames per chunk. A model's output may depend on its batch (and on its thread count), so equal
chunks are what makes the memories of different engines bit-identical.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..episode import Frame
from ..episode import Episode
from ..memory import EpisodeMemory, Keep, ProjectionSettings, split_per_frame
from ..models.base import Features, RelevanceModel
from ..store.frames import FrameStore
from ..views import project_views, read_equirect_frame, read_frame


@dataclass
class FramePlan:
    """What an engine has to encode for one memory: plain data, sent to Ray workers as it is."""

    episode: Episode
    settings: ProjectionSettings  # resolved
    keep: Keep
    key: str
    root: Path
    todo: list[tuple[Frame, str]]  # (frame, hash) of the frames whose file is missing or incomplete
    stored_keys: tuple[str, ...]

    @classmethod
    def of(cls, memory: EpisodeMemory) -> "FramePlan":
        return cls(memory.episode, memory.settings, memory.keep, memory.key, memory.root, memory.missing(),
                   memory.stored_keys)

    def write(self, frame_hash: str, features: Features) -> None:
        """Store one encoded frame (atomic, so concurrent writers of the same frame are safe)."""
        FrameStore(self.root).write(frame_hash, features, self.key)


def remove_orphans(plans: Sequence[FramePlan]) -> None:
    """After an engine's run: remove what its workers on this host left when killed mid-write (they were
    restarted and their work redone)."""
    for root in dict.fromkeys(plan.root for plan in plans):
        FrameStore(root).remove_orphans()


@dataclass(frozen=True)
class Chunk:
    """Frames of one plan encoded in one batch."""

    plan: int                    # position in the list of plans
    frames: tuple[Frame, ...]
    hashes: tuple[str, ...]


@dataclass
class EncodeReport:
    """What an engine did: frames encoded, wall seconds, and seconds spent in each stage (summed over workers)."""

    frames: int = 0
    chunks: int = 0
    seconds: float = 0.0
    stages: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0


def default_batch_frames(device: str | None) -> int:
    """Frames per chunk: 8 on a CPU (48 faces); 16 on a GPU, so that one chunk fills BLIP-2's 64-view batches."""
    return 16 if device is not None and str(device).startswith("cuda") else 8


def plan_chunks(plans: Sequence[FramePlan], batch_frames: int) -> list[Chunk]:
    """The chunks of all plans; see the module docstring."""
    if batch_frames < 1:
        raise ValueError(f"batch_frames must be at least 1, got {batch_frames}")
    seen: set[tuple[str, str]] = set()
    chunks = []
    for i, plan in enumerate(plans):
        unique = []
        for frame, frame_hash in plan.todo:
            if (plan.key, frame_hash) not in seen:
                seen.add((plan.key, frame_hash))
                unique.append((frame, frame_hash))
        for start in range(0, len(unique), batch_frames):
            part = unique[start:start + batch_frames]
            chunks.append(Chunk(i, tuple(f for f, _ in part), tuple(h for _, h in part)))
    return chunks


def decode(frame: Frame, settings: ProjectionSettings) -> np.ndarray:
    """The decoded frame as `views.materialize` reads it: JPEG sources at the smallest size the views allow."""
    if settings.candidates == "frames":
        return read_frame(frame)
    return read_equirect_frame(frame, settings.face_size, settings.decode_fov)


def project(image: np.ndarray, settings: ProjectionSettings) -> list[np.ndarray]:
    """One frame's candidate views in view order (layout order, or the frame itself), OpenCV on the CPU."""
    if settings.candidates == "frames":
        return [image]
    return project_views(image, settings.layout.names, settings.face_size, settings.interpolation)


def project_on_device(images: Sequence[np.ndarray], settings: ProjectionSettings, device) -> list[np.ndarray]:
    """`project` of several frames with the torch path (`grid_sample`) on `device`, rounded to uint8: it equals
    OpenCV's faces up to rounding (OpenCV samples at 1/32 px), so memories built this way differ in the last bits."""
    import torch

    from ..projection.batch import project_cubemap_batch

    if settings.candidates == "frames":
        return list(images)
    batch = torch.from_numpy(np.stack(images)).to(device)
    faces = project_cubemap_batch(batch, settings.face_size, settings.interpolation,
                                  tuple(v.angles for v in settings.layout.views))
    pixels = faces.round_().clamp_(0, 255).to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()
    return [face for frame in pixels for face in frame]


def device_projection(mode: str, device) -> bool:
    """Whether to project on the model's device: "auto" does so on a GPU, where it takes the remap off the CPU
    threads that decode; "cpu" never, "device" always."""
    if mode not in ("auto", "cpu", "device"):
        raise ValueError(f"projection must be auto, cpu or device, not {mode!r}")
    return mode == "device" or (mode == "auto" and str(device).startswith("cuda"))


def prepare(frame: Frame, settings: ProjectionSettings, on_device: bool) -> tuple[object, dict[str, float]]:
    """The CPU part of a frame: decoded (and projected into its views unless `on_device`), with the seconds spent
    in each stage."""
    t0 = time.perf_counter()
    image = decode(frame, settings)
    t1 = time.perf_counter()
    if on_device or settings.candidates == "frames":
        return image, {"decode": t1 - t0}
    views = project(image, settings)
    return views, {"decode": t1 - t0, "project": time.perf_counter() - t1}


def encode_chunk(model: RelevanceModel, prepared: Sequence, settings: ProjectionSettings, on_device: bool,
                 stored_keys: Sequence[str], stages: dict[str, float]) -> list[Features]:
    """Per-frame features of a chunk whose frames went through `prepare`."""
    t0 = time.perf_counter()
    if on_device:
        views = project_on_device(prepared, settings, getattr(model, "device", "cpu"))
        stages["project"] += time.perf_counter() - t0
    elif settings.candidates == "frames":
        views = list(prepared)
    else:
        views = [v for frame_views in prepared for v in frame_views]
    t1 = time.perf_counter()
    features = split_per_frame(model.encode(views), len(prepared), stored_keys)
    stages["encode"] += time.perf_counter() - t1
    return features


def write_chunk(plan: FramePlan, chunk: Chunk, features: Sequence[Features], stages: dict[str, float]) -> None:
    t0 = time.perf_counter()
    for frame_hash, part in zip(chunk.hashes, features):
        plan.write(frame_hash, part)
    stages["write"] += time.perf_counter() - t0
