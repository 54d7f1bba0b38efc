"""Episodes: the frames of one recorded walk, in time order, with optional poses and timestamps.

Two layouts load:
- a folder of frames (png, jpg, jpeg, webp) in time order by natural sort of the file names ("f2" before "f10");
- an OpenEQA episode folder: `NNNNN-rgb.png` frames, each with its 4x4 camera-to-world pose in `NNNNN.txt`
  (depth images `NNNNN-depth.png` are ignored).
A video file or a ROS bag loads too (`load_episode`, through `omnieqa.recordings`). The types (`Episode`, `Frame`,
`Pose`) live in `episode_types`, below both this module and the recordings that build them too.
Whether frames are equirectangular (2:1) or perspective is detected from the file headers and can be overridden.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .checks import check_at_least, check_choice
from .episode_types import Episode, Frame, FrameKind, Pose, classify_frame
from .errors import EpisodeError, ImageError
from .images import IMAGE_SUFFIXES, image_size

_OPENEQA_RGB = re.compile(r"^(\d+)-rgb\.png$")


@dataclass(frozen=True)
class RotationFilterResult:
    """The paper's *w/o rotation* observation setting: what `drop_rotation_frames` kept."""

    episode: Episode
    kept: int
    total: int

    @property
    def dropped(self) -> int:
        return self.total - self.kept

    def summary(self) -> str:
        return f"kept {self.kept} of {self.total} frames ({self.dropped} turned in place)"


def _natural_key(name: str) -> list:
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def _resolve_kind(paths: list[Path], kind: str) -> tuple[FrameKind, tuple[int, int]]:
    check_choice(kind, ("auto", "equirect", "perspective"), "frame kind")
    sizes = [image_size(p) for p in paths]
    first_size = sizes[0]
    for path, size in zip(paths, sizes):
        if size != first_size:
            raise EpisodeError(path, f"is {size[0]}x{size[1]} but the episode's first frame {paths[0].name} is "
                                     f"{first_size[0]}x{first_size[1]}; all frames of an episode must share a size")
    detected = classify_frame(first_size)
    if kind == "auto":
        return detected, first_size
    if kind == "equirect" and detected != "equirect":
        raise ImageError(paths[0], f"is {first_size[0]}x{first_size[1]}, not 2:1 as an equirectangular frame "
                                   "must be; load the episode as perspective frames instead")
    return kind, first_size  # type: ignore[return-value]


def load_folder(path: str | Path, kind: str = "auto") -> Episode:
    """Episode from a folder of image files, in natural-sort order of their names."""
    root = _existing_folder(path)
    paths = sorted((p for p in root.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: _natural_key(p.name))
    if not paths:
        raise EpisodeError(root, f"no frames found (looked for {', '.join(IMAGE_SUFFIXES)} files)")
    frames = tuple(Frame(index=i, path=p) for i, p in enumerate(paths))
    resolved, size = _resolve_kind(paths, kind)
    return Episode(name=root.name, root=root, frames=frames, kind=resolved, size=size)


def load_openeqa(path: str | Path, kind: str = "auto") -> Episode:
    """Episode from an OpenEQA folder: `NNNNN-rgb.png` frames with 4x4 poses in `NNNNN.txt`."""
    root = _existing_folder(path)
    numbered = sorted((int(m.group(1)), p) for p in root.iterdir() if (m := _OPENEQA_RGB.match(p.name)))
    if not numbered:
        raise EpisodeError(root, "no OpenEQA frames found (expected files named NNNNN-rgb.png)")
    frames = []
    for i, (number, rgb) in enumerate(numbered):
        pose_file = rgb.with_name(rgb.name.replace("-rgb.png", ".txt"))
        frames.append(Frame(index=i, path=rgb, pose=_read_pose(pose_file) if pose_file.exists() else None))
    resolved, size = _resolve_kind([f.path for f in frames], kind)
    return Episode(name=root.name, root=root, frames=tuple(frames), kind=resolved, size=size)


def load_episode(path: str | Path, kind: str = "auto", recording=None, cache_dir: str | Path | None = None) -> Episode:
    """Episode from either layout: OpenEQA when the folder holds `NNNNN-rgb.png` files, else a plain folder; or
    from a recording (a video file or a ROS bag, `omnieqa.recordings`), sampled as `recording` (RecordingOptions;
    default: 1 frame per second) says and extracted under `cache_dir` [default: the default cache]."""
    from .recordings import is_recording, load_recording

    if is_recording(path):
        return load_recording(path, recording, cache_dir)
    root = _existing_folder(path)
    if any(_OPENEQA_RGB.match(p.name) for p in root.iterdir()):
        return load_openeqa(root, kind)
    return load_folder(root, kind)


def drop_rotation_frames(episode: Episode, tolerance: float = 0.05) -> RotationFilterResult:
    """Drop the frames produced by turning in place: those within `tolerance` metres of the previous kept frame.

    The first frame is always kept; kept frames keep their original indices (so view ids stay comparable between
    the two observation settings). Every frame needs a pose.
    """
    check_at_least(tolerance, 0, "rotation tolerance", " m")
    missing = [f for f in episode.frames if f.pose is None]
    if missing:
        raise EpisodeError(missing[0].path, f"has no pose ({len(missing)} of {len(episode)} frames lack one); "
                                            "the w/o-rotation setting needs a pose for every frame")
    kept = [episode.frames[0]]
    for frame in episode.frames[1:]:
        if np.linalg.norm(frame.pose.position - kept[-1].pose.position) > tolerance:
            kept.append(frame)
    return RotationFilterResult(replace(episode, frames=tuple(kept)), kept=len(kept), total=len(episode))


def _existing_folder(path: str | Path) -> Path:
    root = Path(path)
    if not root.exists():
        raise EpisodeError(root, "episode folder not found")
    if not root.is_dir():
        raise EpisodeError(root, "is a file; an episode is a folder of frames, a video file or a ROS bag")
    return root


def _read_pose(path: Path) -> Pose:
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise EpisodeError(path, "pose file holds something other than numbers; expected a 4x4 matrix") from None
    if values.size != 16:
        raise EpisodeError(path, f"pose file holds {values.size} numbers; expected 16 (a 4x4 matrix)")
    if not np.all(np.isfinite(values)):
        raise EpisodeError(path, "pose file holds a non-finite number")
    return Pose.from_matrix(values.reshape(4, 4))
