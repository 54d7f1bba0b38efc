"""Ingest: build an episode's memory (with a relevance model) and write what a person can look at.

With a model, every frame is projected and encoded once into the episodic memory (`omnieqa.memory`). Writes into
the output folder:
- `contact_sheet.png`: frames with their candidate views, the layout's (the six cube faces by default; at most
  `sheet_rows` frames, evenly spaced in time);
- `faces/NNNNNN_<view name>.png` when `save_faces` is set;
- `ingest.json`: the episode, settings, counts, the view ids, the memory's key and size, and the seconds spent.

`ingest_many` does this for many episodes in one go: the frames of all of them are encoded by one engine
(`omnieqa.engines`: the local pipeline, or Ray), then each episode gets its own output folder.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from .checks import check_choice, check_device, check_face_size, check_folder
from .contact_sheet import assemble_sheet, contact_sheet_row
from .episode import Episode, drop_rotation_frames, load_episode
from .errors import EpisodeError, OmniEQAError
from .images import IMAGE_SUFFIXES
from .images import write_image
from .layouts import parse_layout
from .memory import KEEPS, ProjectionSettings, build_memory
from .store import atomic_write, default_cache_dir
from .models.spec import parse_spec
from .progress import progress_bar
from .projection.maps import check_interpolation
from .views import auto_face_size, candidate_views, iter_episode_views


@dataclass(frozen=True)
class IngestResult:
    episode: str
    frames: int
    views: int
    face_size: int
    seconds: float
    out: Path
    contact_sheet: Path
    memory: Path | None = None
    memory_bytes: int = 0


def sheet_frames(n: int, rows: int) -> set[int]:
    """Positions (0..n-1) of the frames shown on a contact sheet of at most `rows` rows, evenly spaced."""
    return set(np.round(np.linspace(0, n - 1, min(n, rows))).astype(int).tolist())


def check_ingest(episodes: Sequence[Episode], out: str | Path, face_size: int | None = None,
                 interpolation: str = "bilinear", keep: str = "all", device: str | None = None, model=None,
                 cache_dir: str | Path | None = None, candidates: str = "cube") -> None:
    """Check every setting of an ingest before a model loads or a frame is projected: the episodes are
    equirectangular, the face size fits their frames, the layout and the options are known and the folders are
    usable."""
    parse_layout(candidates)
    for episode in episodes:
        if episode.kind != "equirect":
            raise EpisodeError(episode.root, f"frames are {episode.size[0]}x{episode.size[1]}, not "
                                             "equirectangular (2:1); ingest projects 360-degree frames to cube faces")
        check_face_size(face_size, episode.size[0])
    check_interpolation(interpolation)
    check_choice(keep, KEEPS, "keep")
    check_device(device)
    check_folder(out, "the output folder")
    if model is not None:
        check_folder(cache_dir or default_cache_dir(), "the memory cache")
        if isinstance(model, str):
            parse_spec(model)


def ingest(episode: Episode | str | Path, out: str | Path, face_size: int | None = None, no_rotation: bool = False,
           interpolation: str = "bilinear", save_faces: bool = False, sheet_rows: int = 24,
           show_progress: bool = True, model=None, cache_dir: str | Path | None = None, keep: str = "all",
           device: str | None = None, extra: dict | None = None, candidates: str = "cube") -> IngestResult:
    """Ingest an equirectangular episode; see the module docstring. `model`: a spec string or a RelevanceModel
    (None: project only); `candidates`: the layout (`omnieqa.layouts`) of the memory, the contact sheet and the
    saved faces; `extra`: more entries for ingest.json."""
    episode = load_episode(episode) if not isinstance(episode, Episode) else episode
    check_ingest([episode], out, face_size, interpolation, keep, device, model, cache_dir, candidates)
    if no_rotation:
        episode = drop_rotation_frames(episode).episode
    face_size = face_size or auto_face_size(episode)
    out = Path(out)  # created by its first file: a failed ingest leaves no empty folder
    start = time.perf_counter()
    memory = None
    settings = ProjectionSettings(candidates, face_size, interpolation)
    if model is not None:
        from .models import load_model

        relevance = load_model(model, device=device) if isinstance(model, str) else model
        memory = build_memory(episode, relevance, cache_dir, settings, keep=keep, show_progress=show_progress)
    shown = sheet_frames(len(episode), sheet_rows)
    wanted = episode.frames if save_faces else [f for i, f in enumerate(episode.frames) if i in shown]
    rows = []
    faces_iter = iter_episode_views(replace(episode, frames=tuple(wanted)), settings.layout.names, face_size,
                                    interpolation, settings.decode_fov)
    positions = {f.index: i for i, f in enumerate(episode.frames)}
    for frame, image, faces in progress_bar(faces_iter, total=len(wanted), description="projecting frames",
                                            enabled=show_progress):
        if save_faces:
            for name, pixels in faces.items():
                write_image(out / "faces" / f"{frame.index:06d}_{name}.png", pixels)
        if positions[frame.index] in shown:
            rows.append(contact_sheet_row(f"{frame.index:06d} {frame.path.name}"[:38], image, faces))
    seconds = time.perf_counter() - start
    title = f"{episode.name}: {len(rows)} of {len(episode)} frames, {face_size}px faces"
    sheet = write_image(out / "contact_sheet.png", assemble_sheet(rows, title))
    views = candidate_views(episode, settings.candidates)
    result = IngestResult(episode.name, len(episode), len(views), face_size, round(seconds, 3), out, sheet,
                          memory.root if memory else None, memory.disk_bytes() if memory else 0)
    summary = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(result).items()}
    summary.update(root=str(episode.root), candidates=settings.candidates, interpolation=interpolation,
                   no_rotation=no_rotation,
                   model=memory.model.spec if memory else None, memory_key=memory.key if memory else None,
                   keep=keep if memory else None, view_ids=[v.id for v in views], **(extra or {}))
    atomic_write(out / "ingest.json", (json.dumps(summary, indent=2) + "\n").encode())
    return result


def find_episodes(root: str | Path) -> list[Path]:
    """Every folder under `root` (itself included) that holds frames, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise EpisodeError(root, "--episodes-root folder not found")
    found = sorted({p.parent for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()})
    if not found:
        raise EpisodeError(root, f"no episode folders found (no {', '.join(IMAGE_SUFFIXES)} files below it)")
    return found


def output_folders(folders: Sequence[Path], out: Path, root: Path | None = None) -> list[Path]:
    """Where each episode's outputs go: `out` itself for a single episode, else `out/<path below root>` or
    `out/<folder name>`; two episodes may not share one."""
    if len(folders) == 1 and root is None:
        return [out]
    named = [out / (f.relative_to(root) if root is not None and f != root else Path(f.name)) for f in folders]
    seen: dict[Path, Path] = {}
    for folder, target in zip(folders, named):
        if target in seen:
            raise OmniEQAError(f"episodes {seen[target]} and {folder} would both write to {target}; pass "
                               "--episodes-root so that their outputs are named by their paths")
        seen[target] = folder
    return named


def ingest_many(folders: Sequence[str | Path | Episode], out: str | Path, model=None, engine=None, episodes_root=None,
                face_size: int | None = None, no_rotation: bool = False, interpolation: str = "bilinear",
                cache_dir: str | Path | None = None, keep: str = "all", show_progress: bool = True,
                candidates: str = "cube", **options) -> tuple[list[IngestResult], object]:
    """Ingest several episodes (folders, or Episodes loaded before); their frames are encoded by `engine` (an `omnieqa.engines` engine holding the
    model) before each episode's outputs are written. `model`: a RelevanceModel, used for the memories' keys.
    Returns the results and the engine's EncodeReport (None without a model)."""
    from .memory import ProjectionSettings

    episodes = [folder if isinstance(folder, Episode) else load_episode(folder) for folder in folders]
    check_ingest(episodes, out, face_size, interpolation, keep, options.get("device"), model, cache_dir, candidates)
    episodes = [drop_rotation_frames(e).episode if no_rotation else e for e in episodes]
    targets = output_folders([e.root for e in episodes], Path(out), Path(episodes_root) if episodes_root else None)
    report = None
    if model is not None:
        from .engines import plan_memories

        settings = [ProjectionSettings(candidates, face_size or auto_face_size(e), interpolation) for e in episodes]
        report = engine.encode(plan_memories(episodes, model, cache_dir, settings, keep), show_progress)
    # the engine's work is shared by the episodes: each ingest.json records all of it
    extra = {"engine": {"name": type(engine).__name__, "episodes": len(episodes), "frames_encoded": report.frames,
                        "seconds": round(report.seconds, 3)}} if report is not None else None
    results = [ingest(e, target, face_size, False, interpolation, model=model, cache_dir=cache_dir, keep=keep,
                      show_progress=show_progress, extra=extra, candidates=candidates, **options)
               for e, target in zip(episodes, targets)]
    return results, report
