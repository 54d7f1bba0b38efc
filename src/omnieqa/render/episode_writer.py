"""Rendered episodes on disk: `NNNNN-rgb.png` frames with their `NNNNN.txt` poses, the layout `load_episode` reads.

Every file is written to a temporary name beside it and renamed into place, the pose before the frame; a frame
whose PNG exists is finished and skipped on a re-run, so an interrupted render resumes where it stopped.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

#: OpenCV's fastest PNG setting (its default when no level is given): zlib level 1 with the run-length strategy;
#: measured on rendered 2048x1024 frames about 2x faster than an explicit level 1 or 3, and 4x faster than PIL
PNG_PARAMS = [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def frame_path(out: Path, number: int) -> Path:
    return out / f"{number:05d}-rgb.png"


def pose_path(out: Path, number: int) -> Path:
    return out / f"{number:05d}.txt"


def write_atomic(path: Path, data: bytes) -> None:
    """Write bytes to path through a temporary file in the same folder and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 (H, W, 3) RGB image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def pose_text(camera_to_world: np.ndarray) -> str:
    """The 4x4 matrix as OpenEQA's extract-frames.py saves it (np.savetxt, 6 decimals)."""
    return "".join(" ".join(f"{v:.6f}" for v in row) + "\n" for row in np.asarray(camera_to_world, np.float64))


def write_frame(out: Path, number: int, pose: np.ndarray, render: Callable[[np.ndarray], np.ndarray]) -> bool:
    """Render and write one frame unless its PNG is already there; True when it was written."""
    if frame_path(out, number).exists():
        return False
    out.mkdir(parents=True, exist_ok=True)
    image = render(pose)
    write_atomic(pose_path(out, number), pose_text(pose).encode())
    write_atomic(frame_path(out, number), encode_png(image))
    return True
