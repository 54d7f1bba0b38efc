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
from urllib.parse import unquote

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

    def bounds(self) -> np.ndarray:
        """(2, 3) float64 lowest and highest world coordinates of the scene's vertices, metres."""
        return np.stack([np.min([b.vertices.min(axis=0) for b in self.batches], axis=0),
                         np.max([b.vertices.max(axis=0) for b in self.batches], axis=0)]).astype(np.float64)


def check_up(up: str) -> str:
    if up not in UP_TO_WORLD:
        raise ParameterError(f"--up must be z (HM3D's stored axes) or y (standard glTF), not {up!r}")
    return up


#: glTF extensions a file may require that trimesh's loader reads into what the rasteriser draws: specular-
#: glossiness materials and WebP textures it converts, unlit materials (the rasteriser draws every material unlit).
#: Anything else a file requires (KTX2 or Basis textures, Draco, quantised meshes, texture transforms) would be
#: dropped or misread, so the file is refused instead of rendered wrong.
SUPPORTED_REQUIRED = frozenset({"KHR_materials_pbrSpecularGlossiness", "EXT_texture_webp", "KHR_materials_unlit"})
DRACO = "KHR_draco_mesh_compression"
_HM3D_GLB = "download the hm3d-val-glb-v0.2 set (plain GLB with JPEG/PNG textures) and point at its .glb files"


def gltf_json(path: Path) -> dict | None:
    """The JSON document of a `.gltf` file or of a GLB's first chunk; None for a file that is neither (trimesh
    then gets to read it as whatever it is). A `.gltf` that is not JSON is a RenderError."""
    if path.suffix.lower() == ".gltf":
        try:
            meta = json.loads(path.read_bytes())
        except ValueError as exc:
            raise RenderError(path, f"is not a glTF JSON file ({exc})") from None
        return meta if isinstance(meta, dict) else None
    # A GLB starts with a 12-byte header and a JSON chunk; reading it costs nothing next to loading the scene.
    with path.open("rb") as f:
        head = f.read(20)
        if len(head) < 20 or head[:4] != b"glTF":
            return None
        length, kind = struct.unpack("<II", head[12:20])
        if kind != 0x4E4F534A:  # "JSON"
            return None
        try:
            meta = json.loads(f.read(length))
        except ValueError:
            return None
    return meta if isinstance(meta, dict) else None


def _listed(meta: dict, key: str) -> set[str]:
    names = meta.get(key, [])
    return {n for n in names if isinstance(n, str)} if isinstance(names, list) else set()


def _uses_draco(meta: dict) -> bool:
    if DRACO in _listed(meta, "extensionsUsed") | _listed(meta, "extensionsRequired"):
        return True
    meshes = meta.get("meshes", [])
    return any(isinstance(p, dict) and DRACO in (p.get("extensions") or {})
               for m in (meshes if isinstance(meshes, list) else []) if isinstance(m, dict)
               for p in (m.get("primitives") or []))


def external_files(path: Path, meta: dict) -> list[tuple[str, str]]:
    """(what, uri) of every buffer and image a glTF document references by URI (not data: URIs, not the GLB's own
    binary chunk); what is e.g. "buffer 0" or "image 2"."""
    found = []
    for kind in ("buffers", "images"):
        entries = meta.get(kind, [])
        for k, entry in enumerate(entries if isinstance(entries, list) else []):
            uri = entry.get("uri") if isinstance(entry, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                found.append((f"{kind[:-1]} {k}", uri))
    return found


def _resolve(folder: Path, uri: str) -> Path | None:
    """The file trimesh's resolver reads for a URI: the URI as written (it decodes no %-escapes), without leading
    slashes, or its last part, below the scene's folder (it reads nothing outside); None when none exists."""
    root = folder.resolve()
    for name in (uri.strip(), uri.strip().lstrip("/"), Path(uri).name):
        candidate = (root / name).resolve()
        if candidate.is_relative_to(root) and candidate.is_file():
            return candidate
    return None


def check_scene_file(path: str | Path) -> Path:
    """The scene path, or a RenderError naming what the loader cannot read: a missing scene file, Basis-compressed
    textures that only habitat reads, Draco-compressed meshes, a required glTF extension outside
    SUPPORTED_REQUIRED, or a buffer or image file the glTF references that is not there."""
    path = Path(path)
    if not path.is_file():
        raise RenderError(path, "scene file not found")
    meta = (gltf_json(path) if path.suffix.lower() in (".glb", ".gltf") else None) or {}
    extensions = _listed(meta, "extensionsUsed") | _listed(meta, "extensionsRequired")
    if path.name.lower().endswith(".basis.glb") or "KHR_texture_basisu" in extensions:
        raise RenderError(path, f"has Basis-compressed textures (KHR_texture_basisu), which only habitat-sim reads; "
                                f"{_HM3D_GLB}")
    if _uses_draco(meta):
        raise RenderError(path, f"has Draco-compressed meshes ({DRACO}), which the renderer does not decode; "
                                "export the scene without Draco compression")
    unsupported = sorted(_listed(meta, "extensionsRequired") - SUPPORTED_REQUIRED)
    if unsupported:
        raise RenderError(path, f"requires the glTF extension{'s' if len(unsupported) > 1 else ''} "
                                f"{', '.join(unsupported)}, which the renderer does not support")
    for what, uri in external_files(path, meta):
        if _resolve(path.parent, uri) is None:
            decoded = path.parent / unquote(uri)
            hint = f"; {decoded.name} is there, but the loader decodes no %-escapes" if decoded.is_file() else ""
            raise RenderError(path.parent / uri, f"not found ({what} of {path.name}){hint}")
    return path


def scene_files(path: str | Path) -> list[Path]:
    """The files a scene is read from, checked by `check_scene_file`: the scene itself, then the buffers and images
    it references."""
    path = check_scene_file(path)
    meta = (gltf_json(path) if path.suffix.lower() in (".glb", ".gltf") else None) or {}
    return [path, *(_resolve(path.parent, uri) for _, uri in external_files(path, meta))]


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
