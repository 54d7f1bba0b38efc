"""Candidate views of an episode and their pixels.

A candidate is one pinhole view of an equirectangular frame, named by `omnieqa.layouts` ("000123/front",
"000123/y45p0f90"), or a whole perspective frame ("000123"). Selections, caches, reports and logs all name views
by these ids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import numpy as np

from .episode import Episode, Frame
from .errors import EpisodeError, ImageError, ParameterError
from .images import image_size, jpeg_reduction, read_image
from .layouts import ViewSpec, parse_layout, parse_view_name
from .projection import equirect_to_cubemap, equirect_to_views


@dataclass(frozen=True, order=True)
class CandidateView:
    """A view of frame `frame` (episode index): the pinhole view named `face` (a cube face or
    "y<yaw>p<pitch>f<fov>", see `omnieqa.layouts`), or the frame itself when face is None."""

    frame: int
    face: str | None = None

    @property
    def id(self) -> str:
        return f"{self.frame:06d}" if self.face is None else f"{self.frame:06d}/{self.face}"

    @property
    def spec(self) -> ViewSpec | None:
        """Where the view looks (yaw, pitch, fov in degrees); None for a whole frame."""
        return None if self.face is None else parse_view_name(self.face)

    @classmethod
    def parse(cls, view_id: str) -> "CandidateView":
        """Inverse of `id`: "000123/front", "000123/y45p0f90" or "000123"."""
        frame, _, face = view_id.partition("/")
        if not frame.isdigit():
            raise ParameterError(f"not a view id: {view_id!r} (expected 'NNNNNN' or 'NNNNNN/<view>')")
        if face:
            parse_view_name(face)
        return cls(int(frame), face or None)

    @classmethod
    def looking(cls, frame: int, spec: ViewSpec) -> "CandidateView":
        return cls(frame, spec.name)


def view_layout(views: Iterable[CandidateView]) -> tuple[np.ndarray, np.ndarray]:
    """Where candidates sit, as the selectors take it: (N,) frame index of each view, and (N,) bool whether it
    looks sideways (|pitch| < 45 degrees, e.g. a front, right, back or left face, or a whole frame) rather than
    up or down."""
    views = list(views)
    sideways = {face: face is None or CandidateView(0, face).spec.horizontal for face in {v.face for v in views}}
    return (np.array([v.frame for v in views], dtype=np.int64),
            np.array([sideways[v.face] for v in views], dtype=bool))


def auto_face_size(episode: Episode) -> int:
    """Face size that samples the frames about one-to-one at face centres: a quarter of the frame width
    (512 px for the paper's 2048x1024 frames)."""
    return max(1, episode.size[0] // 4)


def candidate_views(episode: Episode, candidates: str = "cube") -> list[CandidateView]:
    """All candidates of an episode in view order (frame by frame, each frame's views in layout order):
    `candidates` is a layout (`omnieqa.layouts`) or "frames"."""
    if candidates == "frames":
        return [CandidateView(f.index) for f in episode.frames]
    layout = parse_layout(candidates)
    if episode.kind != "equirect":
        raise EpisodeError(episode.root, f"frames are perspective; {layout.spec} candidates need equirectangular "
                                         "frames (use candidates='frames')")
    return [CandidateView(f.index, name) for f in episode.frames for name in layout.names]


def decode_size(face_size: int, fov_deg: float = 90.0) -> int:
    """The 90-degree face size whose decoding resolution serves views of `face_size` px and `fov_deg` degrees:
    a narrower view samples the frame more densely at its centre (by tan(45) / tan(fov / 2))."""
    return face_size if fov_deg >= 90.0 else math.ceil(face_size / math.tan(math.radians(fov_deg) / 2.0))


def read_frame(frame: Frame, face_size: int | None = None) -> np.ndarray:
    """Decode a frame as uint8 RGB; JPEG equirectangular frames decode at the smallest size that 90-degree faces
    of `face_size` px allow (see `decode_size` for narrower views)."""
    reduce = 1
    if face_size is not None and frame.path.suffix.lower() in (".jpg", ".jpeg"):
        reduce = jpeg_reduction(image_size(frame.path)[0], face_size)
    return read_image(frame.path, reduce=reduce)


def read_equirect_frame(frame: Frame, face_size: int | None = None, decode_fov: float = 90.0) -> np.ndarray:
    """`read_frame` at the resolution views of `face_size` px and `decode_fov` degrees need (`decode_size`),
    checking that the decoded image is 2:1; the error names the frame's file."""
    image = read_frame(frame, None if face_size is None else decode_size(face_size, decode_fov))
    h, w = image.shape[:2]
    if w != 2 * h:
        raise ImageError(frame.path, f"is {w}x{h}, not 2:1 as an equirectangular frame must be")
    return image


def frame_faces(frame: Frame, face_size: int, interpolation: str = "bilinear") -> dict[str, np.ndarray]:
    """The six cube faces of an equirectangular frame."""
    return equirect_to_cubemap(read_equirect_frame(frame, face_size), face_size, interpolation)


def iter_episode_views(episode: Episode, names: Sequence[str], face_size: int, interpolation: str = "bilinear",
                       decode_fov: float = 90.0) -> Iterator[tuple[Frame, np.ndarray, dict[str, np.ndarray]]]:
    """(frame, decoded frame, {view name: (face_size, face_size, 3) view}) for every frame in time order, one
    frame decoded at a time (at the resolution of `decode_fov`, as `materialize` decodes it), the views (layout
    names: cube faces or "y45p-10f75") in the given order."""
    for frame in episode.frames:
        image, views = _decoded_views(frame, names, face_size, interpolation, decode_fov)
        yield frame, image, dict(zip(names, views))


def _decoded_views(frame: Frame, names: Sequence[str], face_size: int, interpolation: str,
                   decode_fov: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """The frame decoded at the resolution views of `decode_fov` degrees need, and its named views from it."""
    image = read_equirect_frame(frame, face_size, decode_fov)
    return image, project_views(image, names, face_size, interpolation)


def project_views(image: np.ndarray, names: Iterable[str], face_size: int,
                  interpolation: str = "bilinear") -> list[np.ndarray]:
    """The named views (`omnieqa.layouts` names) of a decoded 2:1 frame, (face_size, face_size, C) each, in the
    given order, by one remap."""
    angles = tuple(parse_view_name(n).angles for n in names)
    return equirect_to_views(image, angles, face_size, interpolation)


def materialize(episode: Episode, views: Iterable[CandidateView], face_size: int,
                interpolation: str = "bilinear", decode_fov: float = 90.0) -> list[np.ndarray]:
    """Pixels of the given views in the given order; each frame is decoded once, at the resolution views of
    `decode_fov` degrees need (the same for every view of a memory, so a view's pixels never depend on which
    views it is materialized with), and its views are projected by one remap."""
    views = list(views)
    by_index = {f.index: f for f in episode.frames}
    wanted: dict[int, list[str | None]] = {}
    for view in views:
        if view.frame not in by_index:
            raise ValueError(f"view {view.id} names frame {view.frame}, which episode {episode.name} does not have")
        if view.face not in wanted.setdefault(view.frame, []):
            wanted[view.frame].append(view.face)
    pixels: dict[tuple[int, str | None], np.ndarray] = {}
    for index, faces in wanted.items():
        frame = by_index[index]
        if None in faces:
            pixels[index, None] = read_frame(frame)
        names = [n for n in faces if n is not None]
        if names:
            _, projected = _decoded_views(frame, names, face_size, interpolation, decode_fov)
            pixels.update({(index, n): p for n, p in zip(names, projected)})
    return [pixels[v.frame, v.face] for v in views]
