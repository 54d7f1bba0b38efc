"""Candidate layouts: spellings, names that determine their views, layout files, and the projection of any layout
(one remap, OpenCV and torch) against per-view perspective rendering."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.errors import FileError, OmniEQAError, ParameterError
from omnieqa.layouts import CUBE, ViewSpec, check_candidates, parse_layout, parse_view_name, view_name
from omnieqa.memory import ProjectionSettings, settings_key
from omnieqa.projection import (FACES, cubemap_map, equirect_to_cubemap, equirect_to_perspective,
                                equirect_to_views, project_cubemap_batch)
from omnieqa.views import CandidateView, view_layout

angles = st.tuples(st.floats(-540, 540), st.floats(-90, 90), st.floats(1, 179))


def test_cube_and_ring_spellings():
    assert parse_layout("cube") is CUBE and CUBE.names == FACES
    ring = parse_layout("ring:8")
    assert ring.spec == "ring:8" and len(ring.views) == 10
    assert [v.yaw_deg for v in ring.views[:8]] == [0, 45, 90, 135, 180, -135, -90, -45]
    assert ring.names[:3] == ("front", "y45p0f90", "right")  # cube faces keep their names in every layout
    assert ring.names[-2:] == ("top", "bottom") and not any(v.horizontal for v in ring.views[-2:])
    # the same views, spelled otherwise, are the same layout (one memory)
    assert parse_layout("ring:4") is CUBE
    assert parse_layout("views:front,right,back,left,top,bottom") is CUBE
    assert parse_layout("views:" + ",".join(ring.names)).views == ring.views


@settings(max_examples=200, deadline=None)
@given(angles)
def test_names_determine_views(a):
    spec = ViewSpec(*a)
    assert -180 < spec.yaw_deg <= 180 and spec.name == view_name(*a)
    back = parse_view_name(spec.name)
    assert back == spec and back.name == spec.name
    # the stored angles look where the given ones do (up to the 0.1 degree rounding)
    d = lambda y, p: np.array([np.cos(np.radians(p)) * np.sin(np.radians(y)), np.sin(np.radians(p)),  # noqa: E731
                               np.cos(np.radians(p)) * np.cos(np.radians(y))])
    assert np.degrees(np.arccos(np.clip(d(*a[:2]) @ d(spec.yaw_deg, spec.pitch_deg), -1, 1))) < 0.15
    view = CandidateView.looking(12, spec)
    assert CandidateView.parse(view.id) == view and view.spec == spec


@pytest.mark.parametrize("bad, words", [("y45p0", "not a view name"), ("y45p95f90", "pitch"),
                                        ("y45p0f180", "fov"), ("y45.25p0f90", "not a view name"),
                                        ("y0p0f90", "not canonical")])
def test_bad_view_names(bad, words):
    with pytest.raises(ParameterError, match=words):
        parse_view_name(bad)
    with pytest.raises(ParameterError):
        CandidateView.parse(f"000001/{bad}")


def test_layout_files(tmp_path):
    listed = tmp_path / "list.json"
    listed.write_text(json.dumps([{"yaw_deg": 30, "pitch_deg": 0, "fov_deg": 100}, {"yaw_deg": -150}]))
    layout = parse_layout(f"local:{listed}")
    assert layout.names == ("y30p0f100", "y-150p0f90") and layout.spec == "views:y30p0f100,y-150p0f90"
    moved = tmp_path / "elsewhere" / "same.json"
    moved.parent.mkdir()
    moved.write_text(json.dumps({"name": "mine", "views": [{"yaw_deg": 30, "fov_deg": 100},
                                                           {"yaw_deg": 210, "pitch_deg": 0}]}))
    # a layout file's views, not its path or name, enter the memory key
    assert check_candidates(f"local:{moved}") == layout.spec
    class Model:
        def describe(self):
            return {"kind": "stub"}

    key = lambda c: settings_key(Model(), ProjectionSettings(c, 64), "all")  # noqa: E731
    assert key(f"local:{listed}") == key(f"local:{moved}") == key(layout.spec) != key("cube")
    assert key("ring:4") == key("cube")


@pytest.mark.parametrize("content, words", [
    ("{", "is not JSON"),
    ('{"views": []}', "views"),
    ('[{"yaw_deg": 0, "pitch_deg": 100}]', "pitch"),
    ('[{"yaw_deg": 0}, {"yaw_deg": 360}]', "more than once"),
    ('[{"yaw": 0}]', "yaw_deg"),
])
def test_bad_layout_files_name_the_file(tmp_path, content, words):
    path = tmp_path / "layout.json"
    path.write_text(content)
    with pytest.raises(FileError, match=words) as info:
        parse_layout(f"local:{path}")
    assert str(path) in str(info.value)


@pytest.mark.parametrize("spec", ["ring:", "ring:x", "ring:0", "hexagon", "local:missing.json", "views:"])
def test_bad_layout_spellings(spec):
    with pytest.raises(OmniEQAError):
        parse_layout(spec)


@settings(max_examples=25, deadline=None)
@given(st.lists(angles, min_size=1, max_size=4), st.sampled_from(["nearest", "bilinear", "bicubic"]))
def test_views_equal_their_perspective_renders(labelled_panorama, views, interpolation):
    """One remap of a whole layout gives each view exactly as its own perspective render."""
    specs = list(dict.fromkeys(ViewSpec(*a) for a in views))
    together = equirect_to_views(labelled_panorama, [s.angles for s in specs], 48, interpolation)
    for spec, pixels in zip(specs, together):
        alone = equirect_to_perspective(labelled_panorama, *spec.angles, 48, interpolation)
        assert np.array_equal(pixels, alone)


def test_cube_layout_is_the_cubemap(labelled_panorama):
    h, w = labelled_panorama.shape[:2]
    faces = equirect_to_cubemap(labelled_panorama, 40)
    views = equirect_to_views(labelled_panorama, [v.angles for v in CUBE.views], 40)
    assert all(np.array_equal(faces[f], v) for f, v in zip(FACES, views))
    assert cubemap_map(h, w, 40) is cubemap_map(h, w, 40)  # cached, shared


def test_torch_path_projects_any_layout(labelled_panorama):
    ring = parse_layout("views:y30p10f60,y-120p-20f110,top")
    expected = equirect_to_views(labelled_panorama, [v.angles for v in ring.views], 32)
    got = project_cubemap_batch(torch.from_numpy(labelled_panorama[None].copy()), 32,
                                angles=tuple(v.angles for v in ring.views))
    assert got.shape == (1, 3, 3, 32, 32)
    diff = np.abs(got[0].permute(0, 2, 3, 1).numpy() - np.stack(expected).astype(np.float32))
    assert np.percentile(diff, 99) <= 1.0 and diff.max() <= 8  # OpenCV samples at 1/32 px, torch exactly


def test_view_layout_marks_sideways_views():
    views = [CandidateView(0, n) for n in parse_layout("ring:8").names] + [CandidateView(1)]
    frames, horizontal = view_layout(views)
    assert frames.tolist() == [0] * 10 + [1]
    assert horizontal.tolist() == [True] * 8 + [False, False, True]
    assert view_layout([CandidateView(0, "y0p44.9f90"), CandidateView(0, "y0p-45f90")])[1].tolist() == [True,
                                                                                                        False]


@settings(max_examples=30, deadline=None)
@given(st.tuples(st.floats(-540, 540), st.floats(-90, 90), st.floats(10, 150)))
def test_footprint_is_what_the_view_samples(a):
    """The report's footprint of any view: it holds every panorama pixel the view samples, and its solid angle is
    the view's, 4 asin(sin^2(fov / 2)) for a square pinhole view."""
    from omnieqa.projection.geometry import direction_to_equirect, equirect_directions, view_directions
    from omnieqa.report import footprint_mask

    spec = ViewSpec(*a)
    h, w = 128, 256
    mask = footprint_mask(spec.name, h, w)
    x, y = direction_to_equirect(view_directions(*spec.angles, 24, 24)[6:-6, 6:-6], h, w)  # its inner half
    assert mask[np.clip(np.round(y).astype(int), 0, h - 1), np.round(x).astype(int) % w].all()
    weight = np.cos(np.arcsin(equirect_directions(h, w)[..., 1])) * (2 * np.pi / w) * (np.pi / h)
    half = np.radians(spec.fov_deg) / 2
    assert abs(weight[mask].sum() - 4 * np.arcsin(np.sin(half) ** 2)) < 0.06 + 0.02 * spec.fov_deg / 90


def test_cube_footprints_tile_the_sphere():
    from omnieqa.report import footprint_mask

    masks = np.stack([footprint_mask(f, 64, 128) for f in FACES])
    assert (masks.sum(axis=0) >= 1).all() and (masks.sum(axis=0) == 1).mean() > 0.95
    assert masks[0, 32, 64] and masks[1, 32, 96] and masks[4, 0, 0] and masks[5, 63, 5]
    assert footprint_mask(None, 8, 16).all()
