"""Which directions a pinhole view sees: the geometry behind "does this view contain the whole object?".

A view (yaw, pitch, fov, aspect) is the camera of `geometry.view_directions`: horizontal field of view fov, the
vertical extent scaled by aspect = height / width. What it sees is a convex cone, the directions d whose camera
coordinates (x, y, z) = R^T d satisfy |x| <= tan(fov / 2) z and |y| <= tan(fov / 2) aspect z, so a convex polygon
(an object's outline) is inside the view iff its corners are. Edges count as inside, to a relative 1e-9.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ParameterError
from .geometry import FACE_ANGLES, FACES, _exact_cos_sin, _half_extent, camera_rotation

_EDGE_TOLERANCE = 1e-9


def _extents(fov_deg: float, aspect: float) -> tuple[float, float]:
    if not 0.0 < fov_deg < 180.0:
        raise ParameterError(f"fov_deg {fov_deg}: must be in (0, 180) degrees")
    if not (aspect > 0.0 and math.isfinite(aspect)):
        raise ParameterError(f"aspect {aspect}: must be a positive height / width ratio")
    half = _half_extent(fov_deg)
    return half, half * aspect


def _directions(directions: np.ndarray) -> np.ndarray:
    d = np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ParameterError(f"directions of shape {d.shape}: expected (M, 3)")
    return d


def view_planes(yaw_deg: float, pitch_deg: float, fov_deg: float, aspect: float = 1.0) -> np.ndarray:
    """(4, 3) inward normals n of the view's side planes in the world: d is inside iff n @ d >= 0 for all four."""
    half_x, half_y = _extents(fov_deg, aspect)
    rot = camera_rotation(yaw_deg, pitch_deg)
    right, up, forward = rot[:, 0], rot[:, 1], rot[:, 2]
    return np.stack([half_x * forward - right, half_x * forward + right, half_y * forward - up,
                     half_y * forward + up])


def in_view(directions: np.ndarray, yaw_deg: float, pitch_deg: float, fov_deg: float,
            aspect: float = 1.0) -> np.ndarray:
    """(M,) bool: which world directions (M, 3) (any length) a view sees, in front of its camera."""
    d = _directions(directions)
    planes = view_planes(yaw_deg, pitch_deg, fov_deg, aspect)
    tolerance = _EDGE_TOLERANCE * np.linalg.norm(d, axis=1) * np.linalg.norm(planes, axis=1).max()
    return np.all(d @ planes.T >= -tolerance[:, None], axis=1) & (np.linalg.norm(d, axis=1) > 0)


def contains_whole(directions: np.ndarray, yaw_deg: float, pitch_deg: float, fov_deg: float,
                   aspect: float = 1.0) -> bool:
    """Whether a view sees all of the directions (M, 3): for the corners of a convex polygon, the whole of it."""
    return bool(np.all(in_view(directions, yaw_deg, pitch_deg, fov_deg, aspect)))


def contains_cone(axis: np.ndarray, radius_deg: float, yaw_deg: float, pitch_deg: float, fov_deg: float,
                  aspect: float = 1.0) -> bool:
    """Whether a view sees every direction within radius_deg (degrees, in [0, 90)) of `axis` (3,) (any length):
    the cone is inside the view's convex cone iff its axis is at least sin(radius) inside each side plane."""
    if not 0.0 <= radius_deg < 90.0:
        raise ParameterError(f"radius_deg {radius_deg}: must be in [0, 90) degrees")
    half_x, half_y = _extents(fov_deg, aspect)
    x, y, z = _directions(np.reshape(axis, (1, 3)))[0].tolist()
    length = math.sqrt(x * x + y * y + z * z)
    if length == 0.0:  # no direction: no cone
        return False
    # In scalars, not `view_planes`' arrays: refinement asks this ~100 times a question, and NumPy's overhead on
    # (3,)-vectors made it a third of a warm question's refinement. The planes h f -+ r and h' f -+ u of unit
    # right r, up u and forward f (`camera_rotation`'s columns) have lengths sqrt(h^2 + 1), sqrt(h'^2 + 1).
    cy, sy = _exact_cos_sin(yaw_deg)
    cp, sp = _exact_cos_sin(pitch_deg)
    forward = (sy * cp * x + sp * y + cy * cp * z) / length
    right = (cy * x - sy * z) / length
    up = (-sy * sp * x + cp * y - cy * sp * z) / length
    least = math.sin(math.radians(radius_deg)) - _EDGE_TOLERANCE
    return (half_x * forward - abs(right) >= least * math.sqrt(half_x * half_x + 1.0)
            and half_y * forward - abs(up) >= least * math.sqrt(half_y * half_y + 1.0))


def _clip(polygon: np.ndarray, normal: np.ndarray) -> np.ndarray:
    # Sutherland-Hodgman against the half-space normal @ p >= 0 (a plane through the camera).
    if len(polygon) == 0:
        return polygon
    side = polygon @ normal
    out = []
    for k in range(len(polygon)):
        p, q, sp, sq = polygon[k], polygon[(k + 1) % len(polygon)], side[k], side[(k + 1) % len(polygon)]
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            out.append(p + (q - p) * (sp / (sp - sq)))
    return np.array(out).reshape(-1, 3)


def _area(polygon: np.ndarray) -> float:
    if len(polygon) < 3:
        return 0.0
    return 0.5 * float(np.linalg.norm(np.cross(polygon, np.roll(polygon, -1, axis=0)).sum(axis=0)))


def visible_fraction(corners: np.ndarray, yaw_deg: float, pitch_deg: float, fov_deg: float,
                     aspect: float = 1.0) -> float:
    """Share in [0, 1] of a planar convex polygon's area that a view sees.

    corners: (N, 3) points of the polygon, in order, relative to the camera (the object's outline on its own
    plane; directions of equal length work when the polygon is symmetric about the axis through its centre).
    """
    polygon = _directions(corners)
    total = _area(polygon)
    if total <= 0.0:
        raise ParameterError("corners: the polygon has no area (fewer than 3 distinct, non-collinear points)")
    for normal in view_planes(yaw_deg, pitch_deg, fov_deg, aspect):
        polygon = _clip(polygon, normal)
    return min(1.0, _area(polygon) / total)


def face_fractions(corners: np.ndarray) -> dict[str, float]:
    """Share of a planar convex polygon (as `visible_fraction`) on each cube face it overlaps; they sum to 1."""
    shares = {f: visible_fraction(corners, *FACE_ANGLES[f], 90.0) for f in FACES}
    return {f: s for f, s in shares.items() if s > 0.0}
