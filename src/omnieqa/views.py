"""Candidate views of an episode and their pixels.

A candidate is one cube face of an equirectangular frame ("000123/front") or a whole perspective frame
("000123"). Selections, caches, reports and logs all name views by these ids.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Literal

import numpy as np

from .episode import Episode, Frame
from .errors import EpisodeError, ImageError, ParameterError
from .images import image_size, jpeg_reduction, read_image
from .projection import FACES, equirect_to_cubemap

CandidateKind = Literal["cube", "frames"]


@dataclass(frozen=True, order=True)
class CandidateView:
    """A view of frame `frame` (episode index): a cube face, or the frame itself when face is None."""

    frame: int
    face: str | None = None

    @property
    def id(self) -> str:
        return f"{self.frame:06d}" if self.face is None else f"{self.frame:06d}/{self.face}"

    @classmethod
    def parse(cls, view_id: str) -> "CandidateView":
        """Inverse of `id`: "000123/front" or "000123"."""
        frame, _, face = view_id.partition("/")
        if not frame.isdigit() or (face and face not in FACES):
            raise ParameterError(f"not a view id: {view_id!r} (expected 'NNNNNN' or 'NNNNNN/<face>', face one of "
                             f"{', '.join(FACES)})")
        return cls(int(frame), face or None)


HORIZONTAL_FACES = ("front", "right", "back", "left")


def view_layout(views: Iterable[CandidateView]) -> tuple[np.ndarray, np.ndarray]:
    """Where candidates sit, as the selectors take it: (N,) frame index of each view, and (N,) bool whether it
    looks sideways (a front, right, back or left face, or a whole frame) rather than up or down."""
    views = list(views)
    return (np.array([v.frame for v in views], dtype=np.int64),
            np.array([v.face is None or v.face in HORIZONTAL_FACES for v in views], dtype=bool))


def auto_face_size(episode: Episode) -> int:
    """Face size that samples the frames about one-to-one at face centres: a quarter of the frame width
    (512 px for the paper's 2048x1024 frames)."""
    return max(1, episode.size[0] // 4)


def candidate_views(episode: Episode, candidates: CandidateKind = "cube") -> list[CandidateView]:
    """All candidates of an episode in view order (frame by frame, faces in FACES order)."""
    if candidates == "cube":
        if episode.kind != "equirect":
            raise EpisodeError(episode.root, "frames are perspective; cube-face candidates need equirectangular "
                                             "frames (use candidates='frames')")
        return [CandidateView(f.index, face) for f in episode.frames for face in FACES]
    if candidates == "frames":
        return [CandidateView(f.index) for f in episode.frames]
    raise ParameterError(f"candidates {candidates!r}: expected cube or frames")


def read_frame(frame: Frame, face_size: int | None = None) -> np.ndarray:
    """Decode a frame as uint8 RGB; JPEG equirectangular frames decode at the smallest size `face_size` allows."""
    reduce = 1
    if face_size is not None and frame.path.suffix.lower() in (".jpg", ".jpeg"):
        reduce = jpeg_reduction(image_size(frame.path)[0], face_size)
    return read_image(frame.path, reduce=reduce)


def read_equirect_frame(frame: Frame, face_size: int | None = None) -> np.ndarray:
    """`read_frame`, checking that the decoded image is 2:1; the error names the frame's file."""
    image = read_frame(frame, face_size)
    h, w = image.shape[:2]
    if w != 2 * h:
        raise ImageError(frame.path, f"is {w}x{h}, not 2:1 as an equirectangular frame must be")
    return image


def frame_faces(frame: Frame, face_size: int, interpolation: str = "bilinear") -> dict[str, np.ndarray]:
    """The six cube faces of an equirectangular frame."""
    return equirect_to_cubemap(read_equirect_frame(frame, face_size), face_size, interpolation)


def iter_episode_faces(episode: Episode, face_size: int, interpolation: str = "bilinear"
                       ) -> Iterator[tuple[Frame, np.ndarray, dict[str, np.ndarray]]]:
    """(frame, decoded frame, faces) for every frame in time order, one frame decoded at a time."""
    for frame in episode.frames:
        image = read_equirect_frame(frame, face_size)
        yield frame, image, equirect_to_cubemap(image, face_size, interpolation)


def materialize(episode: Episode, views: Iterable[CandidateView], face_size: int,
                interpolation: str = "bilinear") -> list[np.ndarray]:
    """Pixels of the given views in the given order; each frame is decoded and projected once."""
    by_index = {f.index: f for f in episode.frames}
    whole: dict[int, np.ndarray] = {}
    faces: dict[int, dict[str, np.ndarray]] = {}
    out = []
    for view in views:
        frame = by_index.get(view.frame)
        if frame is None:
            raise ValueError(f"view {view.id} names frame {view.frame}, which episode {episode.name} does not have")
        if view.face is None:
            if frame.index not in whole:
                whole[frame.index] = read_frame(frame)
            out.append(whole[frame.index])
        else:
            if frame.index not in faces:
                faces[frame.index] = frame_faces(frame, face_size, interpolation)
            out.append(faces[frame.index][view.face])
    return out
