"""Unlit textured rasterisation with moderngl on a headless EGL context (Mesa llvmpipe on CPUs, the GPU's EGL
elsewhere): pinhole views, the six cube faces, and equirectangular frames resampled from them.

Colours are the texture's as stored times the base colour factor (habitat-sim renders HM3D stages unlit), with
mipmapped bilinear (trilinear) sampling and a depth test. Camera poses are camera-to-world in habitat's world,
the camera looking down its -z; the cube faces are the project's (DESIGN.md), turned into that frame.
"""

from __future__ import annotations

import ctypes.util
import math
from dataclasses import dataclass

import numpy as np

from ..projection import FACE_ANGLES, FACES, cubemap_to_equirect
from ..projection.geometry import camera_rotation
from ..errors import ParameterError
from .errors import RenderError
from .scene import Scene

_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_position;
in vec2 in_uv;
in vec4 in_colour;
out vec2 uv;
out vec4 colour;
void main() {
    gl_Position = mvp * vec4(in_position, 1.0);
    uv = in_uv;
    colour = in_colour;
}
"""
_FRAGMENT = """
#version 330
uniform sampler2D tex;
in vec2 uv;
in vec4 colour;
out vec4 frag;
void main() {
    frag = vec4(texture(tex, uv).rgb * colour.rgb, 1.0);
}
"""
#: project camera axes (z forward) -> habitat camera axes (looks down -z)
_FLIP_Z = np.diag([1.0, 1.0, -1.0])
NEAR, FAR = 0.01, 1000.0


def face_size_for(width: int) -> int:
    """Cube face size (px) at which a width x width/2 equirectangular frame samples the faces at least one-to-one:
    a face pixel at its centre spans 2/N rad, an equirectangular pixel 2 pi / width."""
    return math.ceil(width / math.pi)


def _projection(hfov_deg: float, width: int, height: int) -> np.ndarray:
    # Square pixels: the vertical extent follows from the aspect ratio, as `projection.geometry.view_directions`.
    fx = 1.0 if hfov_deg == 90.0 else 1.0 / math.tan(math.radians(hfov_deg) / 2.0)
    fy = fx * width / height
    return np.array([[fx, 0, 0, 0], [0, fy, 0, 0],
                     [0, 0, (FAR + NEAR) / (NEAR - FAR), 2 * FAR * NEAR / (NEAR - FAR)], [0, 0, -1, 0]])


def _view(camera_to_world: np.ndarray) -> np.ndarray:
    rotation, position = camera_to_world[:3, :3], camera_to_world[:3, 3]
    view = np.eye(4)
    view[:3, :3] = rotation.T
    view[:3, 3] = -rotation.T @ position
    return view


def face_pose(camera_to_world: np.ndarray, face: str) -> np.ndarray:
    """(4, 4) camera-to-world (habitat camera axes) of the 90-degree camera that renders one cube face."""
    local = _FLIP_Z @ camera_rotation(*FACE_ANGLES[face]) @ _FLIP_Z
    pose = np.array(camera_to_world, np.float64, copy=True)
    pose[:3, :3] = camera_to_world[:3, :3] @ local
    return pose


def _context(gpu: bool):
    try:
        import moderngl
    except ImportError:
        raise RenderError("moderngl", "not installed; install the render extra: pip install 'omnieqa[render]'") from None
    if ctypes.util.find_library("EGL") is None:
        raise RenderError("libEGL.so.1", "not found; install the Debian packages libegl1 and libgl1-mesa-dri "
                                         "(apt-get install libegl1 libgl1-mesa-dri)")
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as exc:
        raise RenderError("EGL", f"no OpenGL 3.3 context ({exc}); install the Debian package libgl1-mesa-dri "
                                 "(Mesa llvmpipe) or a GPU driver with EGL") from None
    renderer = ctx.info.get("GL_RENDERER", "")
    if gpu and "llvmpipe" in renderer.lower():
        ctx.release()
        raise RenderError("EGL", f"--gpu asked for a GPU but EGL offers only {renderer}")
    return ctx


class Rasterizer:
    """One EGL context holding one scene's buffers and textures; render views of it at camera-to-world poses."""

    def __init__(self, scene: Scene, gpu: bool = False):
        import moderngl

        self.ctx = _context(gpu)
        self.renderer = self.ctx.info.get("GL_RENDERER", "")
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.program = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self._draws = []
        for batch in scene.batches:
            vertices = np.zeros(len(batch.vertices), dtype=[("p", "f4", 3), ("uv", "f4", 2), ("c", "u1", 4)])
            vertices["p"], vertices["uv"], vertices["c"] = batch.vertices, batch.uv, batch.colour
            texture = self.ctx.texture(batch.texture.shape[1::-1], 4, np.ascontiguousarray(batch.texture[::-1]))
            texture.build_mipmaps()
            texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            vao = self.ctx.vertex_array(self.program, [(self.ctx.buffer(vertices.tobytes()), "3f 2f 4f1",
                                                        "in_position", "in_uv", "in_colour")],
                                        index_buffer=self.ctx.buffer(batch.faces.tobytes()), index_element_size=4)
            self._draws.append((vao, texture))
        self._targets: dict[tuple[int, int], object] = {}

    def _target(self, width: int, height: int):
        if (width, height) not in self._targets:
            self._targets[(width, height)] = self.ctx.framebuffer(
                color_attachments=[self.ctx.renderbuffer((width, height), 4)],
                depth_attachment=self.ctx.depth_renderbuffer((width, height)))
        return self._targets[(width, height)]

    def _draw(self, camera_to_world: np.ndarray, width: int, height: int, hfov_deg: float):
        """Draw the scene into the (width, height) framebuffer, which it returns."""
        if not 0.0 < hfov_deg < 180.0:
            raise ParameterError(f"--hfov must be in (0, 180) degrees, not {hfov_deg}")
        fbo = self._target(width, height)
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        mvp = _projection(hfov_deg, width, height) @ _view(np.asarray(camera_to_world, np.float64))
        self.program["mvp"].write(mvp.T.astype("f4").tobytes())  # OpenGL reads column-major
        for vao, texture in self._draws:
            texture.use(0)
            vao.render()
        return fbo

    def render(self, camera_to_world: np.ndarray, width: int, height: int, hfov_deg: float = 90.0) -> np.ndarray:
        """(height, width, 3) uint8 RGB pinhole view (horizontal field of view hfov_deg, square pixels)."""
        fbo = self._draw(camera_to_world, width, height, hfov_deg)
        pixels = np.frombuffer(fbo.read(components=3, alignment=1), np.uint8).reshape(height, width, 3)
        return pixels[::-1].copy()  # OpenGL's first row is the bottom one

    def hit_fraction(self, camera_to_world: np.ndarray, face_size: int = 32) -> float:
        """Share of the rays in every direction from a camera that hit a triangle (its six cube faces drawn at
        face_size px, a pixel counting as hit when the depth test wrote to it)."""
        hits = 0
        for face in FACES:
            fbo = self._draw(face_pose(camera_to_world, face), face_size, face_size, 90.0)
            depth = np.frombuffer(fbo.read(attachment=-1, dtype="f4"), np.float32)
            hits += int(np.count_nonzero(depth < 1.0))  # cleared to the far plane, 1.0
        return hits / (6 * face_size * face_size)

    def render_cube(self, camera_to_world: np.ndarray, face_size: int) -> dict[str, np.ndarray]:
        """The six (face_size, face_size, 3) faces keyed as `projection.FACES`, in the camera's own axes."""
        return {f: self.render(face_pose(camera_to_world, f), face_size, face_size) for f in FACES}

    def render_equirect(self, camera_to_world: np.ndarray, width: int, face_size: int | None = None) -> np.ndarray:
        """(width / 2, width, 3) uint8 equirectangular frame: the faces resampled by `cubemap_to_equirect`."""
        faces = self.render_cube(camera_to_world, face_size or face_size_for(width))
        return cubemap_to_equirect(faces, width // 2, width)

    def release(self) -> None:
        self.ctx.release()

    def __enter__(self) -> "Rasterizer":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def parse_size(text: str) -> tuple[int, int]:
    """"1920x1080" -> (1920, 1080)."""
    w, x, h = text.lower().partition("x")
    if not (x and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise ParameterError(f"--perspective takes WIDTHxHEIGHT (e.g. 1920x1080), got {text!r}")
    return int(w), int(h)


@dataclass(frozen=True)
class FrameSpec:
    """What one rendered frame is: equirectangular `width` x `width / 2`, or a pinhole `perspective` (w, h)."""

    width: int = 2048
    perspective: tuple[int, int] | None = None
    hfov: float = 90.0

    def __post_init__(self):
        if self.perspective is None and (self.width < 4 or self.width % 2):
            raise ParameterError(f"--width must be an even number of pixels >= 4, not {self.width}")
        if not 0.0 < self.hfov < 180.0:
            raise ParameterError(f"--hfov must be in (0, 180) degrees, not {self.hfov}")

    def render(self, rasterizer: Rasterizer, camera_to_world: np.ndarray) -> np.ndarray:
        if self.perspective is not None:
            return rasterizer.render(camera_to_world, *self.perspective, self.hfov)
        return rasterizer.render_equirect(camera_to_world, self.width)
