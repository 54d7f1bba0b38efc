"""Projection engine: equirectangular frames to cube faces and gnomonic views (DESIGN.md conventions).

The NumPy/OpenCV functions are imported here; the torch batch path (`project_cubemap_batch`) lives in
`omnieqa.projection.batch` and is loaded on first use so that CPU-only callers never pay torch's import time.
"""

from .equirect import cubemap_to_equirect, equirect_to_cubemap, equirect_to_perspective
from .geometry import FACE_ANGLES, FACES
from .maps import INTERPOLATIONS, cubemap_map, perspective_map

__all__ = ["FACES", "FACE_ANGLES", "INTERPOLATIONS", "cubemap_map", "cubemap_to_equirect", "equirect_to_cubemap",
           "equirect_to_perspective", "perspective_map", "project_cubemap_batch"]


def __getattr__(name: str):
    if name == "project_cubemap_batch":
        from .batch import project_cubemap_batch

        return project_cubemap_batch
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
