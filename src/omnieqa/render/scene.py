"""Scenes for the rasteriser: a GLB/glTF (or any file trimesh reads) as per-texture triangle batches in habitat's world.

HM3D's GLB files are stored z-up; habitat-sim turns them into its y-up world by (x, y, z)_world =
(x_file, z_file, -y_file), which is `up="z"`. `up="y"` takes a standard y-up glTF scene as it is. UVs follow
trimesh's (OpenGL) convention, v = 0 at the bottom of the image, so textures are uploaded bottom row first.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import ParameterError
from .errors import RenderError

Up = Literal["z", "y"]
#: file -> world rotation for each `up` setting (world = M @ file).
UP_TO_WORLD: dict[str, np.ndarray] = {
    "z": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "y": np.eye(3),
}
_WHITE = np.full((1, 1, 4), 255, np.uint8)


@dataclass(frozen=True, eq=False)
class Batch:
    """Triangles sharing one texture: vertices (N, 3) float32 in the world, uv (N, 2) float32, colour (N, 4) uint8
    (base colour factor times vertex colour), faces (M, 3) uint32, texture (H, W, 4) uint8 RGBA, top row first."""

    vertices: np.ndarray
    uv: np.ndarray
    colour: np.ndarray
    faces: np.ndarray
    texture: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    path: Path
    batches: tuple[Batch, ...]

    @property
    def triangles(self) -> int:
        return sum(len(b.faces) for b in self.batches)


def check_up(up: str) -> str:
    if up not in UP_TO_WORLD:
        raise ParameterError(f"--up must be z (HM3D's stored axes) or y (standard glTF), not {up!r}")
    return up


def _glb_extensions(path: Path) -> set[str]:
    # A GLB starts with a 12-byte header and a JSON chunk; reading it costs nothing next to loading the scene.
    with path.open("rb") as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            return set()
        length, kind = struct.unpack("<II", head[12:20])
        if kind != 0x4E4F534A:  # "JSON"
            return set()
        try:
            meta = json.loads(f.read(length))
        except ValueError:
            return set()
    return set(meta.get("extensionsUsed", [])) | set(meta.get("extensionsRequired", []))


def check_scene_file(path: str | Path) -> Path:
    """The scene path, or a RenderError for a missing file or Basis-compressed textures that only habitat reads."""
    path = Path(path)
    if not path.is_file():
        raise RenderError(path, "scene file not found")
    basis = "KHR_texture_basisu" in _glb_extensions(path) if path.suffix.lower() == ".glb" else False
    if path.name.lower().endswith(".basis.glb") or basis:
        raise RenderError(path, "has Basis-compressed textures, which only habitat-sim reads; download the "
                                "hm3d-val-glb-v0.2 set (plain GLB with JPEG/PNG textures) and point at its .glb files")
    return path


def _factor(material) -> np.ndarray:
    """Base colour factor (4,) float in [0, 1]; trimesh keeps PBR factors as uint8 and simple ones as floats."""
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        factor = getattr(material, "diffuse", None)
    if factor is None:
        return np.ones(4)
    raw = np.asarray(factor).reshape(-1)
    value = raw / 255.0 if raw.dtype == np.uint8 or raw.max() > 1.0 else raw.astype(np.float64)
    return np.concatenate([value, np.ones(4 - len(value))])[:4]


def _image(material):
    return getattr(material, "baseColorTexture", None) or getattr(material, "image", None)


def load_scene(path: str | Path, up: str = "z") -> Scene:
    """Every triangle of a scene file in habitat's y-up world, grouped by texture."""
    import trimesh

    path = check_scene_file(path)
    rotation = UP_TO_WORLD[check_up(up)]
    try:
        loaded = trimesh.load(str(path), force="scene")
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise RenderError(path, f"cannot be read as a scene ({type(exc).__name__}: {exc})") from None
    groups: dict[int, list] = {}
    textures: dict[int, np.ndarray] = {}
    for node in loaded.graph.nodes_geometry:
        transform, name = loaded.graph[node]
        mesh = loaded.geometry[name]
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            continue
        n = len(mesh.vertices)
        visual = mesh.visual
        uv = getattr(visual, "uv", None)
        material = getattr(visual, "material", None)
        image = _image(material) if material is not None else None
        factor = _factor(material) if material is not None else np.ones(4)
        if uv is None or len(uv) != n:
            uv = np.zeros((n, 2))
        if visual.kind == "vertex" or visual.kind == "face":
            vertex_colour = np.asarray(visual.vertex_colors, np.float64) / 255.0
        else:
            vertex_colour = np.ones((n, 4))
        key = id(image)  # materials that share an image share one texture and one draw call
        if key not in textures:
            textures[key] = _WHITE if image is None else np.asarray(image.convert("RGBA"), np.uint8)
        colour = np.clip(np.round(vertex_colour * factor * 255.0), 0, 255).astype(np.uint8)
        # node transform (in file axes), then file -> world; no mesh copies (HM3D scenes are large)
        to_world = rotation @ np.asarray(transform, np.float64)[:3]
        vertices = (np.asarray(mesh.vertices, np.float64) @ to_world[:, :3].T + to_world[:, 3]).astype(np.float32)
        faces = np.asarray(mesh.faces, np.int64)
        groups.setdefault(key, []).append((vertices, np.asarray(uv, np.float32), colour,
                                           faces))
    if not groups:
        raise RenderError(path, "holds no triangles")
    batches = []
    for key, parts in groups.items():
        offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
        batches.append(Batch(vertices=np.concatenate([p[0] for p in parts]), uv=np.concatenate([p[1] for p in parts]),
                             colour=np.concatenate([p[2] for p in parts]),
                             faces=np.concatenate([p[3] + o for p, o in zip(parts, offsets)]).astype(np.uint32),
                             texture=textures[key]))
    return Scene(path=path, batches=tuple(batches))
