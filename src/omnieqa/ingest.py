"""Ingest: project every frame of an episode to cube faces and write what a person can look at.

Writes into the output folder:
- `contact_sheet.png`: each frame with its six faces (at most `sheet_rows` frames, evenly spaced in time);
- `faces/NNNNNN_<face>.png` when `save_faces` is set;
- `ingest.json`: the episode, settings, counts, the view ids and the seconds spent.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .contact_sheet import assemble_sheet, contact_sheet_row
from .episode import Episode, drop_rotation_frames, load_episode
from .errors import EpisodeError
from .images import write_image
from .progress import progress_bar
from .views import auto_face_size, candidate_views, iter_episode_faces


@dataclass(frozen=True)
class IngestResult:
    episode: str
    frames: int
    views: int
    face_size: int
    seconds: float
    out: Path
    contact_sheet: Path


def sheet_frames(n: int, rows: int) -> set[int]:
    """Positions (0..n-1) of the frames shown on a contact sheet of at most `rows` rows, evenly spaced."""
    return set(np.round(np.linspace(0, n - 1, min(n, rows))).astype(int).tolist())


def ingest(episode: Episode | str | Path, out: str | Path, face_size: int | None = None, no_rotation: bool = False,
           interpolation: str = "bilinear", save_faces: bool = False, sheet_rows: int = 24,
           show_progress: bool = True) -> IngestResult:
    """Project all frames of an equirectangular episode; see the module docstring for what is written."""
    if not isinstance(episode, Episode):
        episode = load_episode(episode)
    if episode.kind != "equirect":
        raise EpisodeError(episode.root, f"frames are {episode.size[0]}x{episode.size[1]}, not equirectangular "
                                         "(2:1); ingest projects 360-degree frames to cube faces")
    if no_rotation:
        episode = drop_rotation_frames(episode).episode
    face_size = face_size or auto_face_size(episode)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shown = sheet_frames(len(episode), sheet_rows)
    rows = []
    start = time.perf_counter()
    faces_iter = iter_episode_faces(episode, face_size, interpolation)
    for position, (frame, image, faces) in enumerate(progress_bar(faces_iter, total=len(episode),
                                                                  description="projecting frames",
                                                                  enabled=show_progress)):
        if save_faces:
            for name, pixels in faces.items():
                write_image(out / "faces" / f"{frame.index:06d}_{name}.png", pixels)
        if position in shown:
            rows.append(contact_sheet_row(f"{frame.index:06d} {frame.path.name}"[:38], image, faces))
    seconds = time.perf_counter() - start
    title = f"{episode.name}: {len(rows)} of {len(episode)} frames, {face_size}px faces"
    sheet = write_image(out / "contact_sheet.png", assemble_sheet(rows, title))
    views = candidate_views(episode, "cube")
    result = IngestResult(episode.name, len(episode), len(views), face_size, round(seconds, 3), out, sheet)
    summary = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(result).items()}
    summary.update(root=str(episode.root), interpolation=interpolation, no_rotation=no_rotation,
                   view_ids=[v.id for v in views])
    (out / "ingest.json").write_text(json.dumps(summary, indent=2) + "\n")
    return result
