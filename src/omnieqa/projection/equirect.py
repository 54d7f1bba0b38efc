"""Equirectangular <-> cubemap and gnomonic views on NumPy uint8 images, through cached maps and `cv2.remap`."""

from __future__ import annotations

import numpy as np

from ..checks import check_face_size
from ..errors import ParameterError
from .geometry import FACES
from .maps import cube_to_equirect_map, cubemap_map, perspective_map, views_map


def _check_image(image: np.ndarray, name: str = "image") -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.dtype != np.uint8:
        got = f"{image.dtype} array of shape {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise ValueError(f"{name} must be a uint8 (H, W, C) array, got {got}")
    return image


def _check_equirect(image: np.ndarray) -> np.ndarray:
    _check_image(image)
    h, w = image.shape[:2]
    if w != 2 * h:
        raise ValueError(f"an equirectangular image must be twice as wide as it is high, got {w}x{h}")
    return image


def _size_pair(size: int | tuple[int, int]) -> tuple[int, int]:
    h, w = (size, size) if isinstance(size, (int, np.integer)) else size
    if h < 1 or w < 1:
        raise ParameterError(f"output size {size}: must be positive")
    return int(h), int(w)


def equirect_to_cubemap(image: np.ndarray, face_size: int,
                        interpolation: str = "bilinear") -> dict[str, np.ndarray]:
    """Six (face_size, face_size, C) faces of a 2:1 equirectangular uint8 image, keyed front ... bottom.

    The faces are views into one (6 * face_size, face_size, C) buffer rendered by a single remap.
    """
    _check_equirect(image)
    check_face_size(face_size, image.shape[1])
    stacked = cubemap_map(image.shape[0], image.shape[1], int(face_size), interpolation).remap(image)
    return {face: stacked[k * face_size:(k + 1) * face_size] for k, face in enumerate(FACES)}


def equirect_to_views(image: np.ndarray, angles, size: int, interpolation: str = "bilinear") -> list[np.ndarray]:
    """Square (size, size, C) pinhole views of a 2:1 equirectangular uint8 image, one per (yaw, pitch, fov) in
    degrees of `angles`, rendered by a single remap (views into one buffer). Each equals `equirect_to_perspective`
    of its angles."""
    _check_equirect(image)
    check_face_size(size, image.shape[1])
    angles = tuple((float(y), float(p), float(f)) for y, p, f in angles)
    stacked = views_map(image.shape[0], image.shape[1], angles, int(size), interpolation).remap(image)
    return [stacked[k * size:(k + 1) * size] for k in range(len(angles))]


def equirect_to_perspective(image: np.ndarray, yaw_deg: float, pitch_deg: float, fov_deg: float,
                            size: int | tuple[int, int], interpolation: str = "bilinear") -> np.ndarray:
    """A pinhole view (size or (height, width), horizontal field of view fov_deg) looking at (yaw, pitch).

    yaw turns right (towards +x), pitch looks up; yaw 0 / pitch 0 is the image centre. With fov 90 and square
    size the views at yaw 0, 90, 180, -90 and pitch +-90 are the cube faces, pixel for pixel.
    """
    _check_equirect(image)
    out_h, out_w = _size_pair(size)
    smap = perspective_map(image.shape[0], image.shape[1], float(yaw_deg), float(pitch_deg), float(fov_deg),
                           out_h, out_w, interpolation)
    return smap.remap(image)


def cubemap_to_equirect(faces: dict[str, np.ndarray], height: int, width: int,
                        interpolation: str = "bilinear") -> np.ndarray:
    """Equirectangular (height, width, C) image re-sampled from the six faces of `equirect_to_cubemap`."""
    missing = [f for f in FACES if f not in faces]
    if missing:
        raise ValueError(f"faces is missing {missing}; it needs all of {list(FACES)}")
    first = _check_image(faces["front"], "faces['front']")
    n = first.shape[0]
    for f in FACES:
        if _check_image(faces[f], f"faces[{f!r}]").shape != (n, n, first.shape[2]):
            raise ValueError(f"faces[{f!r}] has shape {faces[f].shape}; all faces must be ({n}, {n}, {first.shape[2]})")
    stacked = np.concatenate([faces[f] for f in FACES], axis=0)
    return cube_to_equirect_map(n, int(height), int(width), interpolation).remap(stacked)
