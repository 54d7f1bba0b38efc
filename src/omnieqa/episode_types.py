"""The data of an episode: its frames in time order, each with an image file and an optional pose and time; and
whether frames are equirectangular or perspective by their shape. Plain types with no loading, so that every
source of episodes (folders and OpenEQA in `episode`, videos and ROS bags in `recordings`) builds the same ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from .errors import ParameterError

FrameKind = Literal["equirect", "perspective"]
_ASPECT_TOLERANCE = 0.01  # relative: 2048x1024 and 2047x1024 both count as 2:1


@dataclass(frozen=True, eq=False)
class Pose:
    """Camera pose: position (3,) in metres and rotation (3, 3) camera-to-world, both float64."""

    position: np.ndarray
    rotation: np.ndarray

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> "Pose":
        """From a (4, 4) homogeneous camera-to-world matrix."""
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise ParameterError(f"a pose matrix must be 4x4, got shape {matrix.shape}")
        return cls(position=matrix[:3, 3].copy(), rotation=matrix[:3, :3].copy())


@dataclass(frozen=True)
class Frame:
    """One recorded frame: its index in the episode (time order), image file, optional pose and time (s)."""

    index: int
    path: Path
    pose: Pose | None = None
    timestamp: float | None = None


@dataclass(frozen=True)
class Episode:
    """An ordered, non-empty sequence of frames of one kind (all equirectangular or all perspective)."""

    name: str
    root: Path
    frames: tuple[Frame, ...]
    kind: FrameKind
    size: tuple[int, int] = field(default=(0, 0))  # (width, height) of the frames

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __getitem__(self, index: int) -> Frame:
        return self.frames[index]


def classify_frame(size: tuple[int, int]) -> FrameKind:
    """'equirect' when width / height is 2 within 1%, else 'perspective'."""
    w, h = size
    return "equirect" if abs(w / h - 2.0) <= 2.0 * _ASPECT_TOLERANCE else "perspective"
