"""Sampling maps: for every output pixel, the source pixel it samples. Computed once per geometry and cached.

A map is built in float64, stored as float32 (for the torch path) and as OpenCV's fixed-point form (for
`cv2.remap`, about twice as fast as float maps because remap would otherwise convert them on every call). All
arrays are read-only so a cached map can be shared safely.

Borders: longitude wraps at the back seam (x is left in [-0.5, W - 0.5] and the remap wraps columns); latitude
clamps at the poles, done in the map by clamping y to the rows the interpolation kernel may read, since OpenCV's
wrap mode would otherwise wrap rows too (for bicubic the outermost row is therefore never a kernel centre).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import ParameterError
from .geometry import FACE_ANGLES, FACES, camera_rotation, direction_to_equirect, equirect_directions, view_directions

# each interpolation's OpenCV flag, by name: OpenCV is imported when a map is first built, not by the modules that
# only check an interpolation's name (a `select` on an existing memory samples no image)
_CV2_FLAGS = {"nearest": "INTER_NEAREST", "bilinear": "INTER_LINEAR", "bicubic": "INTER_CUBIC"}
INTERPOLATIONS = tuple(_CV2_FLAGS)
# cv2.remap refuses an output of SHRT_MAX (32767) rows or more: all the views of a frame are one stacked map (128
# views of 256 px, or six faces of 5462 px, pass it), rendered in blocks of rows below the limit.
MAX_REMAP_ROWS = 32766


@dataclass(frozen=True, eq=False)
class SamplingMap:
    """Where each pixel of an (out_h, out_w) output samples a (src_h, src_w) source; x, y are float32."""

    x: np.ndarray
    y: np.ndarray
    fixed: tuple[np.ndarray, np.ndarray | None]
    src_shape: tuple[int, int]
    interpolation: str
    wrap_columns: bool

    @property
    def shape(self) -> tuple[int, int]:
        return self.x.shape

    def remap(self, image: np.ndarray) -> np.ndarray:
        """Sample a uint8 (src_h, src_w, C) image into (out_h, out_w, C): one `cv2.remap` over all channels per
        block of at most `MAX_REMAP_ROWS` output rows (each output pixel depends on its map entry alone, so the
        blocks give what one call would)."""
        if image.shape[:2] != self.src_shape:
            raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} but this map samples a "
                             f"{self.src_shape[1]}x{self.src_shape[0]} source")
        rows = self.shape[0]
        if rows <= MAX_REMAP_ROWS:
            return self._remap_rows(image, 0, rows)
        out = np.empty((rows, self.shape[1], *image.shape[2:]), dtype=image.dtype)
        for start in range(0, rows, MAX_REMAP_ROWS):
            stop = min(rows, start + MAX_REMAP_ROWS)
            out[start:stop] = self._remap_rows(image, start, stop)
        return out

    def _remap_rows(self, image: np.ndarray, start: int, stop: int) -> np.ndarray:
        import cv2

        m1, m2 = self.fixed
        border = cv2.BORDER_WRAP if self.wrap_columns else cv2.BORDER_REPLICATE
        out = cv2.remap(image, m1[start:stop], None if m2 is None else m2[start:stop],
                        getattr(cv2, _CV2_FLAGS[self.interpolation]), borderMode=border)
        return out[..., None] if image.ndim == 3 and out.ndim == 2 else out  # OpenCV drops a single channel


def check_interpolation(interpolation: str) -> str:
    if interpolation not in INTERPOLATIONS:
        raise ParameterError(f"interpolation {interpolation!r}: expected one of {', '.join(INTERPOLATIONS)}")
    return interpolation


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _build(x: np.ndarray, y: np.ndarray, src_shape: tuple[int, int], interpolation: str,
           wrap_columns: bool) -> SamplingMap:
    import cv2

    x32 = np.ascontiguousarray(x, dtype=np.float32)
    y32 = np.ascontiguousarray(y, dtype=np.float32)
    # For nearest, OpenCV rounds into integer maps and returns no interpolation table (m2 is None).
    m1, m2 = cv2.convertMaps(x32, y32, cv2.CV_16SC2, nninterpolation=interpolation == "nearest")
    fixed = (_readonly(m1), None if m2 is None else _readonly(m2))
    return SamplingMap(_readonly(x32), _readonly(y32), fixed, src_shape, interpolation, wrap_columns)


def _clamp_rows(y: np.ndarray, height: int, interpolation: str) -> np.ndarray:
    margin = 1 if interpolation == "bicubic" and height >= 3 else 0
    return np.clip(y, margin, height - 1 - margin)


def _equirect_map(directions: np.ndarray, src_h: int, src_w: int, interpolation: str) -> SamplingMap:
    x, y = direction_to_equirect(directions, src_h, src_w)
    return _build(x, _clamp_rows(y, src_h, interpolation), (src_h, src_w), interpolation, wrap_columns=True)


@lru_cache(maxsize=32)
def perspective_map(src_h: int, src_w: int, yaw_deg: float, pitch_deg: float, fov_deg: float, out_h: int,
                    out_w: int, interpolation: str = "bilinear") -> SamplingMap:
    """Map of a gnomonic (pinhole) view of an equirectangular source; see `geometry.view_directions`."""
    check_interpolation(interpolation)
    directions = view_directions(yaw_deg, pitch_deg, fov_deg, out_h, out_w)
    return _equirect_map(directions, src_h, src_w, interpolation)


@lru_cache(maxsize=16)
def views_map(src_h: int, src_w: int, angles: tuple[tuple[float, float, float], ...], size: int,
              interpolation: str = "bilinear") -> SamplingMap:
    """Map of square (size, size) pinhole views, (yaw, pitch, fov) degrees each, stacked top to bottom: a
    (len(angles) * size, size) output, so one remap renders every view of a frame."""
    check_interpolation(interpolation)
    directions = np.concatenate([view_directions(yaw, pitch, fov, size, size) for yaw, pitch, fov in angles])
    return _equirect_map(directions, src_h, src_w, interpolation)


CUBE_ANGLES: tuple[tuple[float, float, float], ...] = tuple((*FACE_ANGLES[f], 90.0) for f in FACES)


def cubemap_map(src_h: int, src_w: int, face_size: int, interpolation: str = "bilinear") -> SamplingMap:
    """Map of the six faces stacked top to bottom in FACES order: a (6 * face_size, face_size) output.

    Each face's rows are exactly the 90-degree perspective view of its FACE_ANGLES, so one remap renders all six.
    """
    return views_map(src_h, src_w, CUBE_ANGLES, face_size, interpolation)


@lru_cache(maxsize=8)
def cube_to_equirect_map(face_size: int, out_h: int, out_w: int, interpolation: str = "bilinear") -> SamplingMap:
    """Map of an (out_h, out_w) equirectangular image sampling the six faces stacked as in `cubemap_map`.

    Each pixel samples the face whose camera axis is closest to its direction; coordinates are clamped inside
    that face, so interpolation never reads a neighbouring face of the stack.
    """
    check_interpolation(interpolation)
    d = np.moveaxis(equirect_directions(out_h, out_w), -1, 0)  # (3, H, W): x, y, z
    rotations = np.stack([camera_rotation(*FACE_ANGLES[f]) for f in FACES])  # (6, 3, 3), entries 0 and +-1
    # Each face's rotation only permutes and negates axes: its (right, up, forward) components of a direction are
    # single components of it, signed. So the map needs no (6, H, W, 3) array of every face's components (that
    # took 8-25 s at 2048 px wide), only whole-image selections, and every value is exactly what the rotations give.
    axis = np.argmax(np.abs(rotations), axis=1)  # (6, 3): which of x, y, z is the face's right, up, forward
    sign = np.take_along_axis(rotations, axis[:, None, :], axis=1)[:, 0, :]  # (6, 3): +-1
    face = np.zeros((out_h, out_w), np.intp)  # the face looking most along each pixel's direction
    best = sign[0, 2] * d[axis[0, 2]]
    for k in range(1, len(FACES)):  # as np.argmax over the faces: the first face wins a tie
        forward = sign[k, 2] * d[axis[k, 2]]
        better = forward > best
        face[better], best = k, np.where(better, forward, best)
    right, up = np.empty((out_h, out_w)), np.empty((out_h, out_w))  # the direction in its face's axes
    for k in range(len(FACES)):
        picked = face == k
        right[picked] = sign[k, 0] * d[axis[k, 0]][picked]
        up[picked] = sign[k, 1] * d[axis[k, 1]][picked]
    a, b = right / best, up / best
    col = np.clip((a + 1.0) / 2.0 * face_size - 0.5, 0, face_size - 1)
    row = np.clip((1.0 - b) / 2.0 * face_size - 0.5, 0, face_size - 1) + face * face_size
    return _build(col, row, (6 * face_size, face_size), interpolation, wrap_columns=False)
