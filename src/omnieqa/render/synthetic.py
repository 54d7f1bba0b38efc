"""Synthetic textured scenes for the tests and `benchmarks/render.py`: a box room with its own texture on every
wall, the floor and the ceiling, optional solid-colour marker spheres at known world positions and textured
clutter, saved as GLB stored z-up (as HM3D) or y-up."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..store import atomic_write
from .scene import UP_TO_WORLD

#: the room: x and z in [-HALF, HALF] m, floor at y = 0, ceiling at y = HEIGHT (habitat's world, y up)
HALF, HEIGHT = 5.0, 3.0
#: surface -> (origin, u axis, v axis) of its quad in the world; v points up the wall (towards image top)
SURFACES: dict[str, tuple[tuple, tuple, tuple]] = {
    "wall_-z": ((-HALF, 0.0, -HALF), (2 * HALF, 0, 0), (0, HEIGHT, 0)),
    "wall_+x": ((HALF, 0.0, -HALF), (0, 0, 2 * HALF), (0, HEIGHT, 0)),
    "wall_+z": ((HALF, 0.0, HALF), (-2 * HALF, 0, 0), (0, HEIGHT, 0)),
    "wall_-x": ((-HALF, 0.0, HALF), (0, 0, -2 * HALF), (0, HEIGHT, 0)),
    "floor": ((-HALF, 0.0, HALF), (2 * HALF, 0, 0), (0, 0, -2 * HALF)),
    "ceiling": ((-HALF, HEIGHT, -HALF), (2 * HALF, 0, 0), (0, 0, 2 * HALF)),
}


#: the base colours of `surface_texture` (index % 8) and the words a question can name them by
PALETTE: tuple[tuple[int, int, int], ...] = ((150, 90, 60), (70, 140, 90), (80, 90, 150), (150, 140, 70),
                                             (120, 120, 120), (140, 80, 140), (90, 150, 150), (160, 110, 100))
PALETTE_NAMES: tuple[str, ...] = ("brown", "green", "blue", "yellow", "grey", "purple", "teal", "pink")


@dataclass(frozen=True)
class Marker:
    """A solid-colour sphere: centre (3,) in the world (m), radius (m), RGB colour."""

    centre: tuple[float, float, float]
    radius: float
    colour: tuple[int, int, int]


def surface_texture(index: int, size: int = 64, split: bool = False) -> np.ndarray:
    """(size, size, 3) uint8 smooth pattern with its own hue per surface; `split` makes the top half bright and
    the bottom half dark, so a flipped texture shows."""
    rng = np.random.default_rng(index)
    base = np.array(PALETTE[index % len(PALETTE)], np.float64)
    t = np.linspace(0, 2 * np.pi, size)
    fx, fy, phase = rng.uniform(1, 3), rng.uniform(1, 3), rng.uniform(0, 2 * np.pi)
    wave = 25 * np.sin(fx * t[None, :] + phase) * np.cos(fy * t[:, None])
    image = base + wave[..., None] * np.array([1.0, 0.8, 0.6])
    if split:
        image[: size // 2] += 40
        image[size // 2:] -= 40
    return np.clip(image, 0, 255).astype(np.uint8)


def _pil(image: np.ndarray, fmt: str):
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format=fmt, quality=95) if fmt == "JPEG" else Image.fromarray(image).save(buf, fmt)
    buf.seek(0)
    return Image.open(buf)  # keeps .format, so the GLB stores the image as this format


def _grid(origin, u, v, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    s = np.linspace(0.0, 1.0, n + 1)
    a, b = np.meshgrid(s, s, indexing="xy")
    vertices = np.asarray(origin) + a.reshape(-1, 1) * np.asarray(u) + b.reshape(-1, 1) * np.asarray(v)
    uv = np.stack([a.reshape(-1), b.reshape(-1)], axis=1)
    k = np.arange(n)
    i0 = (k[:, None] * (n + 1) + k[None, :]).reshape(-1)  # lower-left corner of every cell
    faces = np.concatenate([np.stack([i0, i0 + 1, i0 + n + 2], 1), np.stack([i0, i0 + n + 2, i0 + n + 1], 1)])
    return vertices, uv, faces


def _textured(trimesh, vertices, uv, faces, image, factor=(255, 255, 255, 255)):
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=image, baseColorFactor=list(factor))
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return mesh


def _sphere(trimesh, centre, radius: float, subdivisions: int):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    d = sphere.vertices / radius
    uv = np.stack([np.arctan2(d[:, 0], d[:, 2]) / (2 * np.pi) + 0.5, np.arcsin(np.clip(d[:, 1], -1, 1)) / np.pi + 0.5], 1)
    return sphere.vertices + np.asarray(centre), uv, sphere.faces


def box_room(path: str | Path, up: str = "z", markers: Sequence[Marker] = (), subdivisions: int = 1,
             texture_size: int = 64, clutter: int = 0, seed: int = 0) -> Path:
    """Write the room as a GLB at path, stored with `up` as its up axis; returns the path.

    Surfaces alternate PNG and JPEG textures (one material each, the -z wall with `surface_texture(split=True)`);
    markers are untextured spheres whose colour is their base colour factor; `clutter` textured spheres
    (1280 triangles each, 8 shared textures) are scattered inside for benchmark-sized scenes.
    """
    import trimesh

    meshes = room_meshes(trimesh, subdivisions=subdivisions, texture_size=texture_size)
    for m in markers:
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=m.radius)
        sphere.apply_translation(m.centre)
        sphere.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            baseColorFactor=[*m.colour, 255]))
        meshes.append(sphere)
    rng = np.random.default_rng(seed)
    clutter_images = [_pil(surface_texture(k + 10, texture_size), "JPEG") for k in range(8)] if clutter else []
    for k in range(clutter):
        centre = rng.uniform([-HALF + 0.5, 0.3, -HALF + 0.5], [HALF - 0.5, HEIGHT - 0.3, HALF - 0.5])
        meshes.append(_textured(trimesh, *_sphere(trimesh, centre, rng.uniform(0.05, 0.25), 3),
                                clutter_images[k % 8]))
    return save_glb(trimesh, meshes, path, up)


def room_meshes(trimesh, offset=(0.0, 0.0, 0.0), colour: int | None = None, subdivisions: int = 1,
                texture_size: int = 64) -> list:
    """The six textured surfaces of the room (world axes, m) moved by offset (3,): surface k textured with
    `surface_texture(k)` (PNG and JPEG alternating, the -z wall split), or, given a PALETTE index `colour`, every
    surface in that colour (each its own pattern, PNG)."""
    meshes = []
    for k, (name, (origin, u, v)) in enumerate(SURFACES.items()):
        vertices, uv, faces = _grid(np.add(origin, offset), u, v, subdivisions)
        if colour is None:
            image = _pil(surface_texture(k, texture_size, split=name == "wall_-z"), "PNG" if k % 2 == 0 else "JPEG")
        else:
            image = _pil(surface_texture(colour + len(PALETTE) * (k + 1), texture_size), "PNG")
        meshes.append(_textured(trimesh, vertices, uv, faces, image))
    return meshes


def save_glb(trimesh, meshes: list, path: str | Path, up: str = "z") -> Path:
    """Write meshes given in the world (habitat's, y up) as a GLB stored with `up` as its up axis; returns the path."""
    to_file = UP_TO_WORLD[up].T  # world -> file is the inverse of the loader's rotation
    for mesh in meshes:
        mesh.vertices = mesh.vertices @ to_file.T
    path = Path(path)
    atomic_write(path, trimesh.Scene(meshes).export(file_type="glb"))
    return path
