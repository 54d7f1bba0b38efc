"""Projection engine: equirectangular frames to cube faces and gnomonic views (DESIGN.md conventions).

The NumPy/OpenCV functions are imported here; the torch batch path (`project_cubemap_batch`) lives in
`omnieqa.projection.batch` and is loaded on first use so that CPU-only callers never pay torch's import time.
"""

from .._exports import lazy_getattr
from .coverage import contains_cone, contains_whole, face_fractions, in_view, visible_fraction
from .equirect import cubemap_to_equirect, equirect_to_cubemap, equirect_to_perspective, equirect_to_views
from .geometry import FACE_ANGLES, FACES
from .maps import INTERPOLATIONS, cubemap_map, perspective_map, views_map

__all__ = ["FACES", "FACE_ANGLES", "INTERPOLATIONS", "cubemap_map", "cubemap_to_equirect", "equirect_to_cubemap",
           "equirect_to_perspective", "equirect_to_views", "perspective_map", "project_cubemap_batch", "views_map",
           "contains_cone", "contains_whole", "face_fractions", "in_view", "visible_fraction"]

__getattr__ = lazy_getattr(__name__, {"project_cubemap_batch": ".batch"})
