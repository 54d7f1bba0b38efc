"""The rasteriser on synthetic scenes built here: axes, pixel positions, the seam, perspective views, textures."""

from __future__ import annotations

import functools
import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from omnieqa.projection import equirect_to_perspective
from omnieqa.projection.geometry import direction_to_equirect, equirect_directions
from omnieqa.render import Rasterizer, load_scene
from omnieqa.render.errors import RenderError
from omnieqa.render.check import psnr
from omnieqa.render.synthetic import SURFACES, Marker, box_room, surface_texture

MARKERS = (Marker((3.5, 1.2, 0.5), 0.08, (255, 0, 0)), Marker((-3.0, 2.2, 3.2), 0.08, (0, 255, 0)),
           Marker((0.5, 0.6, -3.8), 0.08, (0, 0, 255)), Marker((-3.6, 1.8, -2.5), 0.08, (255, 255, 0)),
           Marker((0.0, 1.5, 4.0), 0.15, (255, 0, 255)))
FLIP_Z = np.diag([1.0, 1.0, -1.0])  # habitat camera axes (looks down -z) <-> the project's (z forward)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return box_room(tmp_path_factory.mktemp("room") / "room.glb", up="z", markers=MARKERS)


@pytest.fixture(scope="module")
def raster(room):
    with Rasterizer(load_scene(room, up="z")) as r:
        yield r


def pose_matrix(position, rotation=np.eye(3)) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def look_at(position, target) -> np.ndarray:
    """Camera-to-world of a camera at position looking at target, upright (habitat axes: it looks down -z)."""
    forward = np.subtract(target, position) / np.linalg.norm(np.subtract(target, position))
    up = np.array([0.0, 0.0, -1.0]) if abs(forward[1]) > 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up) / np.linalg.norm(np.cross(forward, up))
    return pose_matrix(position, np.stack([right, np.cross(right, forward), -forward], 1))


def quaternion_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def marker_mask(image: np.ndarray, colour) -> np.ndarray:
    diff = image.astype(np.int32) - np.asarray(colour, np.int32)
    return np.einsum("hwc,hwc->hw", diff, diff) < 80 ** 2


@functools.lru_cache(maxsize=1)
def weighted_directions(height: int, width: int) -> np.ndarray:
    """Unit directions of the pixel centres times their solid angle (proportional to cos(latitude))."""
    d = equirect_directions(height, width)
    return d * np.sqrt(1.0 - d[..., 1:2] ** 2)


def test_box_room_is_stored_z_up_and_loaded_into_habitats_y_up_world(room):
    scene = load_scene(room, up="z")
    vertices = np.concatenate([b.vertices for b in scene.batches])
    np.testing.assert_allclose(vertices.min(0), [-5, 0, -5], atol=1e-5)
    np.testing.assert_allclose(vertices.max(0), [5, 3, 5], atol=1e-5)
    stored = load_scene(room, up="y")  # the file's own axes: z is up there
    stored_vertices = np.concatenate([b.vertices for b in stored.batches])
    np.testing.assert_allclose(stored_vertices.max(0), [5, 5, 3], atol=1e-5)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(position=st.tuples(st.floats(-1.5, 1.5), st.floats(0.8, 2.2), st.floats(-1.5, 1.5)),
       q=st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.2))
def test_markers_appear_at_their_predicted_equirect_pixel(raster, position, q):
    width = 2048
    rotation = quaternion_matrix(q)
    frame = raster.render_equirect(pose_matrix(position, rotation), width)
    assert frame.shape == (1024, 2048, 3)
    directions = weighted_directions(1024, 2048)
    for marker in MARKERS[:4]:
        expected = FLIP_Z @ rotation.T @ (np.asarray(marker.centre) - position)  # camera frame, project axes
        mask = marker_mask(frame, marker.colour)
        assert mask.sum() > 20
        # the solid-angle centroid of a sphere's image is the direction of its centre
        found = directions[mask].sum(0)
        angle = np.arccos(np.clip(found @ expected / np.linalg.norm(found) / np.linalg.norm(expected), -1, 1))
        assert angle / (2 * np.pi / width) <= 1.0, (marker, angle / (2 * np.pi / width))
        px, py = direction_to_equirect(expected, 1024, 2048)
        assert mask[int(round(float(py))) % 1024, int(round(float(px))) % 2048]


def test_the_back_seam_is_continuous(raster):
    frame = raster.render_equirect(pose_matrix([0.0, 1.5, 0.0]), 512)  # the magenta marker is right behind
    mask = marker_mask(frame, (255, 0, 255))
    left, right = mask[:, :20].sum(), mask[:, -20:].sum()
    assert left > 10 and abs(left - right) <= 0.1 * left
    np.testing.assert_array_equal(np.nonzero(mask[:, 0])[0], np.nonzero(mask[:, -1])[0])
    step = np.abs(np.diff(frame.astype(np.float64), axis=1)).mean(axis=(0, 2))
    seam = np.abs(frame[:, 0].astype(np.float64) - frame[:, -1]).mean()
    assert seam <= 2 * np.median(step) + 1.0


@pytest.mark.parametrize("position,q", [([0.0, 1.5, 0.0], (1, 0, 0, 0)), ([1.0, 1.1, -0.5], (0.9, 0.1, 0.4, -0.05))])
def test_direct_perspective_render_matches_the_view_of_the_equirect_frame(raster, position, q):
    pose = pose_matrix(position, quaternion_matrix(q))
    frame = raster.render_equirect(pose, 2048)
    direct = raster.render(pose, 320, 180, 90.0)
    projected = equirect_to_perspective(frame, 0.0, 0.0, 90.0, (180, 320))
    matched = psnr(direct, projected)
    assert matched >= 30.0
    shifted = raster.render(pose_matrix(np.add(position, [0.3, 0, 0]), pose[:3, :3]), 320, 180, 90.0)
    assert psnr(shifted, projected) < matched - 6.0  # a 0.3 m shift shows


def texture_reference(pose: np.ndarray, width: int, height: int, hfov: float, surface: str,
                      texture: np.ndarray) -> np.ndarray:
    """What a pinhole camera sees of one textured surface, by casting a ray per pixel and sampling the texture
    bilinearly at the hit's (u, v) (glTF: v = 0 at the image top, in trimesh's flipped form v = 1 at the top)."""
    import cv2

    origin, u, v = (np.asarray(x, np.float64) for x in SURFACES[surface])
    t = np.tan(np.radians(hfov) / 2)
    a = (2 * (np.arange(width) + 0.5) / width - 1) * t
    b = (1 - 2 * (np.arange(height) + 0.5) / height) * t * height / width
    rays = np.stack(np.broadcast_arrays(a[None, :], b[:, None], -1.0), -1) @ pose[:3, :3].T
    # camera + k ray = origin + s u + r v  ->  [u v -ray] (s r k) = camera - origin
    system = np.stack(np.broadcast_arrays(u, v, 0.0 * rays), -1)
    system[..., 2] = -rays
    s, r, _ = np.moveaxis(np.linalg.solve(system, pose[:3, 3] - origin), -1, 0)
    n = texture.shape[0]
    return cv2.remap(texture, (s * n - 0.5).astype(np.float32), ((1 - r) * n - 0.5).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)


def test_textures_are_upright_and_every_surface_has_its_own(room, raster):
    data = room.read_bytes()
    length = struct.unpack("<I", data[12:16])[0]
    mimes = {image["mimeType"] for image in json.loads(data[20:20 + length])["images"]}
    assert mimes == {"image/png", "image/jpeg"}
    scene = load_scene(room)
    assert sum(b.texture.shape[0] > 1 for b in scene.batches) == len(SURFACES)
    centre = np.array([0.5, 1.4, -0.3])
    for k, (name, (origin, u, v)) in enumerate(SURFACES.items()):
        pose = look_at(centre, np.asarray(origin) + 0.5 * np.asarray(u) + 0.45 * np.asarray(v))
        view = raster.render(pose, 48, 32, 40.0).astype(np.float64)
        expected = texture_reference(pose, 48, 32, 40.0, name, surface_texture(k, split=name == "wall_-z"))
        assert np.abs(view - expected).mean() < 6.0, name  # JPEG surfaces are compared with their PNG source
        flipped = texture_reference(pose, 48, 32, 40.0, name, surface_texture(k, split=name == "wall_-z")[::-1])
        if name == "wall_-z":
            assert np.abs(view - flipped).mean() > 30.0  # an upside-down texture would fail
    marker = raster.render(look_at(centre, MARKERS[0].centre), 8, 8, 1.0)
    np.testing.assert_allclose(marker.reshape(-1, 3).mean(0), [255, 0, 0], atol=1)  # base colour factor only


def test_up_y_renders_a_y_up_scene_like_the_z_up_one(room, raster, tmp_path):
    y_up = box_room(tmp_path / "y.glb", up="y", markers=MARKERS)
    pose = pose_matrix([0.5, 1.4, -0.2], quaternion_matrix((0.8, 0.2, 0.5, 0.1)))
    reference = raster.render_equirect(pose, 256)
    with Rasterizer(load_scene(y_up, up="y")) as r:
        np.testing.assert_array_equal(r.render_equirect(pose, 256), reference)
    with Rasterizer(load_scene(y_up, up="z")) as r:
        assert psnr(r.render_equirect(pose, 256), reference) < 20


def test_missing_egl_gives_a_one_line_error_naming_the_package(room, monkeypatch):
    import ctypes.util

    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RenderError, match="libegl1") as info:
        Rasterizer(load_scene(room))
    assert "\n" not in str(info.value)
