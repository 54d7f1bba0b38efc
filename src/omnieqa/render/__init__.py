"""Rendering HM3D scenes at OpenEQA's poses: equirectangular (or pinhole) episodes from GLB scenes, headless.

scene.py loads scenes with trimesh (z-up -> habitat's y-up), poses.py reads pose files and OpenEQA's pickled
agent states safely, rasterizer.py draws with moderngl on EGL, episode_writer.py writes resumable atomic frames,
openeqa.py maps OpenEQA's states onto the HM3D download, check.py compares renders with OpenEQA's frames.
Importing this package loads no OpenGL; the rasteriser starts its context on first use.
"""

from .errors import RenderError
from .poses import read_pose_folder, read_pose_txt, read_state, state_camera_to_world
from .rasterizer import FrameSpec, Rasterizer, face_size_for
from .scene import load_scene

__all__ = ["FrameSpec", "Rasterizer", "RenderError", "face_size_for", "load_scene", "read_pose_folder",
           "read_pose_txt", "read_state", "state_camera_to_world"]
