"""Rendered episodes on disk: `NNNNN-rgb.png` frames with their `NNNNN.txt` poses, the layout `load_episode` reads,
and `render.json`, the settings they were rendered with.

Every file is written by `store.atomic_write` (a temporary name beside it, then a rename), the pose before the
frame. A frame is finished when its PNG exists and the pose beside it is the one asked for now, so a re-run
resumes where it stopped and re-renders only frames whose pose changed. A re-run with other settings than
`render.json` records is refused (`overwrite` renders the folder again); the temporary files of a killed renderer
are removed by the next run (`store.remove_orphans`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..store import atomic_write, file_hash, remove_orphans
from .errors import RenderError
from .rasterizer import FrameSpec

#: OpenCV's fastest PNG setting (its default when no level is given): zlib level 1 with the run-length strategy;
#: measured on rendered 2048x1024 frames about 2x faster than an explicit level 1 or 3, and 4x faster than PIL
PNG_PARAMS = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
SETTINGS_FILE = "render.json"
#: bump when the same settings would render other pixels (camera model, sampling, resampling)
RENDER_FORMAT = 1


def frame_path(out: Path, number: int) -> Path:
    return out / f"{number:05d}-rgb.png"


def pose_path(out: Path, number: int) -> Path:
    return out / f"{number:05d}.txt"


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 (H, W, 3) RGB image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def pose_text(camera_to_world: np.ndarray) -> str:
    """The 4x4 matrix as OpenEQA's extract-frames.py saves it (np.savetxt, 6 decimals)."""
    return "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in np.asarray(camera_to_world, np.float64))


def render_settings(spec: FrameSpec, up: str, scene_files: list[Path]) -> dict:
    """What decides a folder's pixels besides the poses: the frame geometry (`hfov` only for pinhole frames, where
    it applies), the scene's axes and a content hash of the scene's files (the scene, then its external buffers
    and images)."""
    perspective = None if spec.perspective is None else f"{spec.perspective[0]}x{spec.perspective[1]}"
    scene = "+".join(file_hash(f) for f in scene_files)
    return {"format": RENDER_FORMAT, "width": spec.width if perspective is None else None,
            "perspective": perspective, "hfov": spec.hfov if perspective is not None else None, "up": up,
            "scene": scene}


def _has_frames(out: Path) -> bool:
    return out.is_dir() and any(out.glob("[0-9]*-rgb.png"))


def check_settings(out: Path, settings: dict, overwrite: bool = False) -> None:
    """Refuse to resume into `out` when its frames were rendered with other settings (RenderError naming the first
    difference), or when it holds frames with no settings record; `overwrite` accepts anything."""
    record = out / SETTINGS_FILE
    if overwrite:
        return
    if not record.is_file():
        if _has_frames(out):
            raise RenderError(out, f"holds frames but no {SETTINGS_FILE} saying how they were rendered; pass "
                                   "--overwrite to render them again")
        return
    try:
        old = json.loads(record.read_text())
    except (OSError, ValueError) as exc:
        raise RenderError(record, f"cannot be read ({exc}); pass --overwrite to render the folder again") from None
    difference = _difference(old if isinstance(old, dict) else {}, settings)
    if difference:
        raise RenderError(record, f"the frames here were rendered with {difference}; pass --overwrite to render "
                                  "them again, or choose another --out")


def _geometry(settings: dict) -> str:
    if settings.get("perspective"):
        return f"--perspective {settings['perspective']} --hfov {settings.get('hfov')}"
    return f"--width {settings.get('width')}"


def _difference(old: dict, new: dict) -> str | None:
    """The first setting in which two records differ, as the user would write both; None when they agree."""
    if old.get("format") != new["format"]:
        return f"renderer format {old.get('format')}, not this omnieqa's {new['format']}"
    if _geometry(old) != _geometry(new):
        return f"{_geometry(old)}, not {_geometry(new)}"
    if old.get("up") != new["up"]:
        return f"--up {old.get('up')}, not --up {new['up']}"
    if old.get("scene") != new["scene"]:
        return f"another scene (content hash {str(old.get('scene'))[:12]}..., this one {new['scene'][:12]}...)"
    return None


def pending(out: Path, poses: list[tuple[int, np.ndarray]], overwrite: bool = False) -> list[tuple[int, np.ndarray]]:
    """The (number, pose) of `poses` still to render: all with `overwrite`, else those whose PNG is missing or whose
    pose file beside it holds another pose."""
    if overwrite:
        return list(poses)
    return [(n, p) for n, p in poses if not (frame_path(out, n).is_file() and _written_pose(out, n) == pose_text(p))]


def _written_pose(out: Path, number: int) -> str | None:
    try:
        return pose_path(out, number).read_text()
    except OSError:
        return None


def start_folder(out: Path, settings: dict, overwrite: bool = False) -> None:
    """Ready `out` for its first new frame: remove what killed writers left, with `overwrite` every frame of an
    earlier render (so a render killed half-way resumes with no old frame left; pose files are rewritten frame by
    frame, and may be the very poses being rendered), then record `settings`."""
    out.mkdir(parents=True, exist_ok=True)
    remove_orphans(out)
    if overwrite:
        for old in out.glob("[0-9]*-rgb.png"):
            old.unlink()
    atomic_write(out / SETTINGS_FILE, json.dumps(settings, indent=1).encode())


def write_frame(out: Path, number: int, pose: np.ndarray, render: Callable[[np.ndarray], np.ndarray]) -> None:
    """Render and write one frame: an older frame of another pose goes first, so that a kill between the pose and
    the PNG leaves the frame missing (rendered again), never an old frame beside a new pose."""
    image = render(pose)
    frame_path(out, number).unlink(missing_ok=True)
    atomic_write(pose_path(out, number), pose_text(pose).encode())
    atomic_write(frame_path(out, number), encode_png(image))
