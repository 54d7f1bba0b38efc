"""The projection engine against independent references: a literal float64 implementation of the paper's
formula, py360convert, the labelled panorama, bright dots in known directions, and the round trip."""

from __future__ import annotations

import math
import re

import numpy as np
import py360convert
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from omnieqa.images import read_image
from omnieqa.projection import (FACE_ANGLES, FACES, cubemap_map, cubemap_to_equirect, equirect_to_cubemap,
                                equirect_to_perspective)

from conftest import REPO, real_photo_panoramas, sample_photo

# Face bases written out from DESIGN.md, independently of the package: (right, up, forward) of each face camera.
BASES = {
    "front": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "right": ((0, 0, -1), (0, 1, 0), (1, 0, 0)),
    "back": ((-1, 0, 0), (0, 1, 0), (0, 0, -1)),
    "left": ((0, 0, 1), (0, 1, 0), (-1, 0, 0)),
    "top": ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
    "bottom": ((1, 0, 0), (0, 0, 1), (0, -1, 0)),
}
PY360_KEYS = {"front": "F", "right": "R", "back": "B", "left": "L", "top": "U", "bottom": "D"}


def reference_face(image: np.ndarray, face: str, n: int) -> np.ndarray:
    """The paper's backward sampling in float64: pixel centres, bilinear, longitude wrap, latitude clamp."""
    h, w = image.shape[:2]
    j, i = np.meshgrid(np.arange(n), np.arange(n))
    a = 2.0 * (j + 0.5) / n - 1.0
    b = 1.0 - 2.0 * (i + 0.5) / n
    right, up, fwd = (np.array(v, dtype=np.float64) for v in BASES[face])
    v = a[..., None] * right + b[..., None] * up + fwd
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    theta = np.arctan2(v[..., 0], v[..., 2])
    phi = np.arcsin(np.clip(v[..., 1], -1.0, 1.0))
    px = (theta / (2 * np.pi) + 0.5) * w - 0.5
    py = np.clip((0.5 - phi / np.pi) * h - 0.5, 0, h - 1)
    x0 = np.floor(px).astype(int)
    y0 = np.floor(py).astype(int)
    fx = (px - x0)[..., None]
    fy = (py - y0)[..., None]
    xa, xb = x0 % w, (x0 + 1) % w
    ya, yb = y0, np.minimum(y0 + 1, h - 1)
    img = image.astype(np.float64)
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bottom = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bottom * fy


@pytest.fixture(scope="module", params=real_photo_panoramas())
def photo_path(request):
    return request.param


@pytest.fixture(scope="module")
def photo(photo_path) -> np.ndarray:
    return read_image(photo_path)


def test_faces_match_float64_reference(photo):
    n = photo.shape[1] // 4
    faces = equirect_to_cubemap(photo, n)
    for face in FACES:
        diff = np.abs(faces[face].astype(np.float64) - reference_face(photo, face, n)).mean()
        assert diff < 0.5, f"{face}: mean abs diff {diff:.3f} grey levels"


# Foliage: py360convert's edge-inclusive grid is offset from the pixel-centre grid by up to half a pixel, which on
# this texture alone moves pixels by ~9 grey levels; on py360convert's own grid we match it to 0.0 (next test).
HIGH_FREQUENCY = {"omnicv_data_equirect_temp1_1024x512.jpg"}


def test_faces_agree_with_py360convert(photo, photo_path):
    n = photo.shape[1] // 4
    ours = equirect_to_cubemap(photo, n)
    theirs = py360convert.e2c(photo, face_w=n, mode="bilinear", cube_format="dict")
    for face in FACES:
        dists = {other: np.abs(ours[face].astype(np.float64) - theirs[PY360_KEYS[other]]).mean() for other in FACES}
        best, second = sorted(dists.values())[:2]
        assert dists[face] == best, f"{face} is closest to another py360convert face: {dists}"
        assert second > 4 * best, f"{face}: margin too small {dists}"
        if photo_path.name not in HIGH_FREQUENCY:
            assert dists[face] < 2.0, f"{face}: {dists[face]:.2f} grey levels from py360convert"


@pytest.mark.parametrize("path", real_photo_panoramas() + [pytest.param(sample_photo(name), id=name) for name in
                                                            ("00_living_room.jpg", "02_bedroom_suite.jpg")])
def test_py360convert_grid_is_reproduced_to_opencv_rounding(path):
    # py360convert samples tangents -1..1 at the first and last pixel centres: a field of view with
    # tan(fov / 2) = n / (n - 1). Through that grid our sampling agrees with it except where OpenCV's remap
    # rounds (sample positions in 1/32 px steps, fixed-point weights): measured on these panoramas with OpenCV
    # 5.1, at most 0.038% of the pixels (0.078% of one face, omnicv's) differ, by 1-2 grey levels, up to 7 on
    # foliage.
    photo = read_image(path)
    n = photo.shape[1] // 4
    theirs = py360convert.e2c(photo, face_w=n, mode="bilinear", cube_format="dict")
    fov = math.degrees(2 * math.atan(n / (n - 1)))
    differing = 0
    for face, (yaw, pitch) in FACE_ANGLES.items():
        view = equirect_to_perspective(photo, yaw, pitch, fov, n)
        diff = np.abs(view.astype(np.int64) - theirs[PY360_KEYS[face]]).max(axis=-1)
        assert diff.mean() < 0.01, f"{face}: {diff.mean():.4f} grey levels from py360convert on its own grid"
        assert (diff > 0).mean() < 0.001 and diff.max() <= 8, f"{face}: {(diff > 0).mean():.5f}, {diff.max()}"
        differing += int((diff > 0).sum())
    conventions = (REPO / "docs" / "design.md").read_text()
    stated = re.search(r"at\s+most\s+([\d.]+)%\s+of\s+pixels\s+differ", conventions)
    assert stated, "docs/design.md's conventions state the share of pixels that differ from py360convert"
    assert differing / (6 * n * n) <= float(stated.group(1)) / 100, f"{differing / (6 * n * n):.5%} differ"


LABEL_COLOURS = {  # the flat colour of each face of the labelled panorama (read off the image)
    "front": (137, 0, 217), "right": (0, 255, 1), "back": (0, 180, 179),
    "left": (180, 179, 0), "top": (254, 0, 0), "bottom": (215, 0, 137),
}


def test_each_face_is_dominated_by_its_label_colour(labelled_panorama):
    faces = equirect_to_cubemap(labelled_panorama, 512)
    for face, pixels in faces.items():
        shares = {name: float((np.abs(pixels.astype(int) - colour).max(axis=-1) < 30).mean())
                  for name, colour in LABEL_COLOURS.items()}
        assert shares[face] > 0.75, (face, shares)
        assert all(share < 0.05 for name, share in shares.items() if name != face), (face, shares)


def _dihedral(img: np.ndarray) -> dict[str, np.ndarray]:
    out = {}
    for k in range(4):
        out[f"rot{k * 90}"] = np.rot90(img, k)
        out[f"rot{k * 90}+mirror"] = np.rot90(img[:, ::-1], k)
    return out


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64) - a.mean()
    b = b.astype(np.float64) - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def _white(img: np.ndarray) -> np.ndarray:
    return (img.min(axis=-1) > 200).astype(np.float64)  # the label text is white


def test_labels_read_upright_and_unmirrored(labelled_panorama):
    import cv2

    n = 512
    faces = equirect_to_cubemap(labelled_panorama, n)
    py360 = py360convert.e2c(labelled_panorama, face_w=n, mode="bilinear", cube_format="dict")
    h, w = labelled_panorama.shape[:2]
    half = 160
    for face in FACES:
        ours = _white(faces[face])
        # Another way 1: py360convert's face, an independent implementation.
        scores = {name: _ncc(t, _white(py360[PY360_KEYS[face]])) for name, t in _dihedral(ours).items()}
        assert max(scores, key=scores.get) == "rot0", (face, scores)
        assert scores["rot0"] > 0.9, (face, scores)
        if face in ("top", "bottom"):
            continue
        # Another way 2: for side faces, the equirectangular crop around the face centre, rescaled to face pixels.
        yaw = FACE_ANGLES[face][0]
        cx = int(round(((yaw / 360.0) % 1.0 + 0.5) % 1.0 * w))
        scale = w / (math.pi * n)  # equirect pixels per face pixel at the face centre
        r = int(round(half * scale))
        rolled = np.roll(labelled_panorama, w // 2 - cx, axis=1)
        crop = rolled[h // 2 - r:h // 2 + r, w // 2 - r:w // 2 + r]
        crop = cv2.resize(crop, (2 * half, 2 * half), interpolation=cv2.INTER_AREA)
        centre = ours[n // 2 - half:n // 2 + half, n // 2 - half:n // 2 + half]
        scores = {name: _ncc(t, _white(crop)) for name, t in _dihedral(centre).items()}
        assert max(scores, key=scores.get) == "rot0", (face, scores)


def _blob_panorama(direction: np.ndarray, h: int, w: int, sigma_deg: float = 1.5) -> np.ndarray:
    theta = ((np.arange(w) + 0.5) / w - 0.5) * 2 * np.pi
    phi = (0.5 - (np.arange(h) + 0.5) / h) * np.pi
    d = np.stack([np.cos(phi)[:, None] * np.sin(theta)[None], np.sin(phi)[:, None] * np.ones((1, w)),
                  np.cos(phi)[:, None] * np.cos(theta)[None]], axis=-1)
    angle = np.arccos(np.clip(d @ direction, -1, 1))
    value = 255 * np.exp(-0.5 * (angle / math.radians(sigma_deg)) ** 2)
    return np.repeat(np.rint(value).astype(np.uint8)[..., None], 3, axis=-1)


def _centroid(img: np.ndarray) -> tuple[float, float]:
    weight = img[..., 0].astype(np.float64)
    weight = np.where(weight > 0.2 * weight.max(), weight, 0.0)
    i, j = np.indices(weight.shape)
    return float((weight * i).sum() / weight.sum()), float((weight * j).sum() / weight.sum())


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), phi=st.floats(-1.45, 1.45))
def test_bright_dot_lands_on_the_right_face_pixel(theta, phi):
    n, h, w = 128, 256, 512
    direction = np.array([math.cos(phi) * math.sin(theta), math.sin(phi), math.cos(phi) * math.cos(theta)])
    projections = {f: np.dot(direction, BASES[f][2]) for f in FACES}
    face = max(projections, key=projections.get)
    right, up, fwd = (np.array(v, dtype=float) for v in BASES[face])
    a = direction @ right / (direction @ fwd)
    b = direction @ up / (direction @ fwd)
    assume(abs(a) < 0.85 and abs(b) < 0.85)  # the blob must lie inside one face
    expected = ((1 - b) / 2 * n - 0.5, (a + 1) / 2 * n - 0.5)
    faces = equirect_to_cubemap(_blob_panorama(direction, h, w), n)
    assert max(faces, key=lambda f: int(faces[f].max())) == face
    got = _centroid(faces[face])
    assert abs(got[0] - expected[0]) <= 1.0 and abs(got[1] - expected[1]) <= 1.0, (face, got, expected)


@settings(max_examples=30, deadline=None)
@given(yaw=st.floats(-180, 180), pitch=st.floats(-80, 80), fov=st.floats(40, 120))
def test_perspective_view_centres_on_its_direction(yaw, pitch, fov):
    h, w = 256, 512
    y, p = math.radians(yaw), math.radians(pitch)
    direction = np.array([math.cos(p) * math.sin(y), math.sin(p), math.cos(p) * math.cos(y)])
    view = equirect_to_perspective(_blob_panorama(direction, h, w), yaw, pitch, fov, (96, 128))
    ci, cj = _centroid(view)
    assert abs(ci - 47.5) <= 1.0 and abs(cj - 63.5) <= 1.0


def test_round_trip_psnr_away_from_poles():
    photo = read_image(sample_photo())
    h, w = photo.shape[:2]
    back = cubemap_to_equirect(equirect_to_cubemap(photo, w // 4), h, w)
    band = slice(h // 8, h - h // 8)  # latitudes within 67.5 degrees
    mse = np.mean((back[band].astype(np.float64) - photo[band]) ** 2)
    psnr = 10 * math.log10(255.0 ** 2 / mse)
    assert psnr > 30.0, f"round-trip PSNR {psnr:.1f} dB"


@pytest.mark.parametrize("interpolation", ["nearest", "bilinear", "bicubic"])
def test_perspective_views_equal_faces(labelled_panorama, interpolation):
    faces = equirect_to_cubemap(labelled_panorama, 256, interpolation)
    for face, (yaw, pitch) in FACE_ANGLES.items():
        view = equirect_to_perspective(labelled_panorama, yaw, pitch, 90, 256, interpolation)
        assert np.array_equal(view, faces[face]), face


@pytest.mark.parametrize("interpolation", ["nearest", "bilinear", "bicubic"])
def test_views_stacked_past_opencvs_row_limit_equal_smaller_stacks(interpolation):
    """cv2.remap refuses an output of 32767 rows or more; 4100 views of 8 px (one stacked map of 32800 rows, the
    block boundary inside view 4095) are rendered in blocks and equal the same views rendered 1000 at a time."""
    from omnieqa.projection import equirect_to_views

    image = np.random.default_rng(0).integers(0, 256, (16, 32, 3), dtype=np.uint8)
    angles = [(float(i % 360 - 180), float(i * 7 % 170 - 85), 60.0 + i % 60) for i in range(4100)]
    whole = equirect_to_views(image, angles, 8, interpolation)
    parts = [v for start in range(0, len(angles), 1000)
             for v in equirect_to_views(image, angles[start:start + 1000], 8, interpolation)]
    assert len(whole) == len(parts) == 4100
    assert all(np.array_equal(a, b) for a, b in zip(whole, parts))


def test_ring_126_views_of_a_frame_are_its_perspective_views():
    """ring:126 (128 views) at 256 px stacks 32768 rows, one past what one remap takes."""
    import cv2

    from omnieqa.layouts import parse_layout
    from omnieqa.views import project_views

    image = cv2.resize(read_image(sample_photo()), (512, 256), interpolation=cv2.INTER_AREA)
    layout = parse_layout("ring:126")
    views = project_views(image, layout.names, 256)
    assert len(views) == 128
    for k in (0, 63, 126, 127):  # the last one straddles the blocks
        assert np.array_equal(views[k], equirect_to_perspective(image, *layout.views[k].angles, 256)), k


def test_maps_are_cached_and_read_only():
    first = cubemap_map(512, 1024, 256, "bilinear")
    assert cubemap_map(512, 1024, 256, "bilinear") is first
    for array in (first.x, first.y, *first.fixed):
        with pytest.raises(ValueError):
            array[0, 0] = 0


def test_torch_batch_matches_opencv(labelled_panorama):
    import torch

    from omnieqa.projection import project_cubemap_batch

    import cv2

    photo = cv2.resize(read_image(sample_photo()), (2048, 1024), interpolation=cv2.INTER_CUBIC)
    frames = np.stack([labelled_panorama, photo])
    for interpolation in ("bilinear", "bicubic"):
        batch = project_cubemap_batch(torch.from_numpy(frames), 512, interpolation)
        assert batch.shape == (2, 6, 3, 512, 512)
        as_float = project_cubemap_batch(torch.from_numpy(frames).permute(0, 3, 1, 2).float(), 512, interpolation)
        assert torch.allclose(batch, as_float)
        for b, frame in enumerate(frames):
            faces = equirect_to_cubemap(frame, 512, interpolation)
            for k, face in enumerate(FACES):
                got = batch[b, k].permute(1, 2, 0).clamp(0, 255).round().numpy()
                diff = np.abs(got - faces[face]).mean()
                assert diff < 1.0, (interpolation, b, face, diff)
