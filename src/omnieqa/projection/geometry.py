"""Viewing geometry of DESIGN.md: axes, cube faces, gnomonic cameras and the equirectangular mapping.

Axes: x right, y up, z forward. A camera with yaw (degrees, positive turns right, towards +x) and pitch (degrees,
positive looks up, towards +y) has the rotation R = R_yaw @ R_pitch whose columns are its right, up and forward
directions in the world. An equirectangular pixel's direction has longitude theta = atan2(x, z) and latitude
phi = asin(y); it lies at u = theta / 2pi + 0.5, v = 0.5 - phi / pi of the image (pixel centres at (k + 0.5) / n).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ParameterError

FACES: tuple[str, ...] = ("front", "right", "back", "left", "top", "bottom")

#: (yaw, pitch) in degrees of the 90-degree camera that sees each cube face upright and unmirrored.
FACE_ANGLES: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "right": (90.0, 0.0),
    "back": (180.0, 0.0),
    "left": (-90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}


def _exact_cos_sin(deg: float) -> tuple[float, float]:
    # Multiples of 90 degrees get exact values, so that the six faces have exactly axis-aligned cameras.
    if float(deg) % 90.0 == 0.0:
        quarter = int(round(deg / 90.0)) % 4
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[quarter]
    rad = math.radians(deg)
    return math.cos(rad), math.sin(rad)


def camera_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) float64 rotation whose columns are the camera's right, up and forward unit vectors."""
    cy, sy = _exact_cos_sin(yaw_deg)
    cp, sp = _exact_cos_sin(pitch_deg)
    r_yaw = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, sp], [0.0, -sp, cp]])
    return r_yaw @ r_pitch


def _half_extent(fov_deg: float) -> float:
    # tan(45 degrees) is 0.9999999999999999 in floating point; a 90-degree face must span exactly [-1, 1].
    return 1.0 if float(fov_deg) == 90.0 else math.tan(math.radians(fov_deg) / 2.0)


def view_directions(yaw_deg: float, pitch_deg: float, fov_deg: float, height: int, width: int) -> np.ndarray:
    """(height, width, 3) float64 world directions (not normalised) of a pinhole camera's pixel centres.

    fov_deg is the horizontal field of view; pixels are square, so the vertical extent is scaled by height/width.
    Pixel (i, j) looks along a * right + b * up + forward with a = (2 (j + 0.5) / width - 1) tan(fov / 2) and
    b = (1 - 2 (i + 0.5) / height) tan(fov / 2) height / width.
    """
    if not 0.0 < fov_deg < 180.0:
        raise ParameterError(f"fov_deg {fov_deg}: must be in (0, 180) degrees")
    half = _half_extent(fov_deg)
    a = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * half
    b = (1.0 - 2.0 * (np.arange(height) + 0.5) / height) * half * (height / width)
    rot = camera_rotation(yaw_deg, pitch_deg)
    right, up, forward = rot[:, 0], rot[:, 1], rot[:, 2]
    return a[None, :, None] * right + b[:, None, None] * up + forward


def direction(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """(3,) float64 unit direction a camera at (yaw, pitch) looks along (exact for multiples of 90 degrees)."""
    return camera_rotation(yaw_deg, pitch_deg)[:, 2]


def _longitude_latitude(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, y, z = directions[..., 0], directions[..., 1], directions[..., 2]
    return np.arctan2(x, z), np.arctan2(y, np.hypot(x, z))  # = asin(y / |d|), accurate near the poles


def yaw_pitch(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw in [-180, 180] and pitch in [-90, 90], degrees, of directions (..., 3) of any length; the inverse of
    `direction` (yaw is 0 straight up or down)."""
    theta, phi = _longitude_latitude(np.asarray(directions, np.float64))
    return np.degrees(theta), np.degrees(phi)


def direction_to_equirect(directions: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (x, y), float64, of directions (..., 3) in a height x width equirectangular image.

    x lies in [-0.5, width - 0.5] (the back seam at both ends), y in [-0.5, height - 0.5]; integer values are
    pixel centres.
    """
    theta, phi = _longitude_latitude(directions)
    u = theta / (2.0 * np.pi) + 0.5
    v = 0.5 - phi / np.pi
    return u * width - 0.5, v * height - 0.5


def equirect_directions(height: int, width: int) -> np.ndarray:
    """(height, width, 3) float64 unit directions of an equirectangular image's pixel centres."""
    theta = ((np.arange(width) + 0.5) / width - 0.5) * 2.0 * np.pi
    phi = (0.5 - (np.arange(height) + 0.5) / height) * np.pi
    cos_phi = np.cos(phi)[:, None]
    return np.stack(np.broadcast_arrays(cos_phi * np.sin(theta)[None, :], np.sin(phi)[:, None],
                                        cos_phi * np.cos(theta)[None, :]), axis=-1)
