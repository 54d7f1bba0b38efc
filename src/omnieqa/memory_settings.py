"""A memory's projection settings (how candidates are made, part of its key) and the error naming the memories
an episode has when the one asked for is missing."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

from .checks import check_at_least, check_face_size
from .episode import Episode, Frame
from .errors import OmniEQAError
from .models.base import RelevanceModel, description_key
from .layouts import Layout, check_candidates, parse_layout
from .projection.maps import check_interpolation
from .store.frames import FORMAT
from .store.manifests import episode_id, existing_settings, write_manifest, write_settings
from .views import CandidateView, auto_face_size


class MemoryNotFoundError(OmniEQAError):
    """No complete memory with the requested settings (when building is not allowed)."""


@dataclass(frozen=True)
class ProjectionSettings:
    """How candidates are made: the views of a layout (`omnieqa.layouts`: cube, ring:N, views:..., a JSON file),
    face_size px square each (None = a quarter of the frame width), or whole frames ("frames"). `candidates` is
    kept in its canonical spelling, so a layout file's views, not its path, enter the memory key."""

    candidates: str = "cube"
    face_size: int | None = None
    interpolation: str = "bilinear"

    def __post_init__(self):
        object.__setattr__(self, "candidates", check_candidates(self.candidates))
        check_at_least(self.face_size, 1, "face size", " px")
        check_interpolation(self.interpolation)

    def resolved(self, episode: Episode) -> "ProjectionSettings":
        if self.candidates == "frames":
            return ProjectionSettings("frames", None, self.interpolation)
        check_face_size(self.face_size, episode.size[0])
        return ProjectionSettings(self.candidates, self.face_size or auto_face_size(episode), self.interpolation)

    @property
    def layout(self) -> Layout | None:
        return None if self.candidates == "frames" else parse_layout(self.candidates)

    @property
    def decode_fov(self) -> float:
        """The fov whose sampling density frames are decoded for (`views.materialize`): the layout's narrowest,
        at most 90 degrees. Views outside the layout (refined ones) are decoded the same way."""
        return min([90.0, *(v.fov_deg for v in self.layout.views)]) if self.layout else 90.0


def frame_views(frame: Frame, settings: ProjectionSettings) -> list[CandidateView]:
    if settings.candidates == "frames":
        return [CandidateView(frame.index)]
    return [CandidateView(frame.index, name) for name in settings.layout.names]


def _describe(settings: dict) -> str:
    """A memory's settings (as settings.json holds them) in words, for the error that lists them."""
    projection = settings.get("projection", {})
    size = f"{projection.get('face_size')}px {projection.get('interpolation')}"
    where = {"frames": "whole frames", "cube": f"{size} faces"}.get(projection.get("candidates"),
                                                                    f"{projection.get('candidates')} views of {size}")
    model = settings.get("description", {})
    return (f"{settings.get('model')} ({where}, keep {settings.get('keep')}, "
            f"{model.get('dtype')} on {model.get('device')})")


def missing_memory(episode: Episode, model: RelevanceModel, settings: ProjectionSettings, keep: str,
                    cache: Path) -> MemoryNotFoundError:
    """The error for a memory that lacks frames when building is not allowed, naming the memories there are."""
    others = [_describe(m) for m in existing_settings(episode_id(episode.name, episode.root), cache)
              if m.get("format") == FORMAT]
    wanted = _describe({"model": model.spec, "description": model.describe(), "projection": asdict(settings),
                        "keep": keep})
    have = "; it has " + ", ".join(others) if others else "; it has none for this episode"
    return MemoryNotFoundError(f"no complete memory of {episode.root} for {wanted} in {cache}{have}. "
                               f"Run `omnieqa ingest {episode.root} --model {model.spec}` with these settings, "
                               "or allow building")


def _model_description(model: RelevanceModel) -> dict:
    """What the features depend on: the model's description without its scoring-only part."""
    return {k: v for k, v in model.describe().items() if k != "scoring"}


def settings_key(model: RelevanceModel, settings: ProjectionSettings, keep: str) -> str:
    return description_key({"format": FORMAT, "model": _model_description(model), "projection": asdict(settings),
                            "keep": keep})


def write_records(memory, manifest: Path, resolved: Sequence[str], records: Sequence[dict]) -> None:
    """The memory's settings.json and the episode's manifest (once every frame is stored)."""
    model = memory.model
    write_settings(memory.root, {"model": model.spec, "fingerprint": description_key(_model_description(model)),
                                 "description": model.describe(), "projection": asdict(memory.settings),
                                 "keep": memory.keep, "stored_keys": list(memory.stored_keys)})
    frames = [frame_record(f, record, r) for f, r, record in zip(memory.episode.frames, resolved, records)]
    write_manifest(manifest, memory.key, {"episode": memory.episode.name, "root": str(memory.episode.root)},
                   frames, memory.view_ids)


def frame_record(frame: Frame, record: dict, resolved: str | None = None) -> dict:
    """A frame's line of the manifest: its hash record, index, path and resolved path."""
    return {**record, "index": frame.index, "path": str(frame.path), "resolved": resolved or str(frame.path.resolve())}
