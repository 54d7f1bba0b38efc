"""projection.coverage: which directions a pinhole view sees, against the views' own pixel directions and maps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omnieqa.errors import ParameterError
from omnieqa.projection import FACE_ANGLES, FACES, contains_whole, equirect_to_perspective, face_fractions, in_view
from omnieqa.projection import visible_fraction
from omnieqa.projection.geometry import (camera_rotation, direction, equirect_directions, view_directions,
                                         yaw_pitch)

yaws = st.floats(-400.0, 400.0)
pitches = st.floats(-90.0, 90.0)
fovs = st.floats(5.0, 170.0)
sizes = st.tuples(st.integers(1, 24), st.integers(1, 24))


@settings(max_examples=60, deadline=None)
@given(yaw=yaws, pitch=pitches, fov=fovs, size=sizes)
def test_pixel_centres_of_a_view_are_inside_it_and_their_opposites_are_not(yaw, pitch, fov, size):
    h, w = size
    d = view_directions(yaw, pitch, fov, h, w).reshape(-1, 3)
    assert in_view(d, yaw, pitch, fov, aspect=h / w).all()
    assert not in_view(-d, yaw, pitch, fov, aspect=h / w).any()  # behind the camera
    assert in_view(d * 7.5, yaw, pitch, fov, aspect=h / w).all()  # length does not matter


@settings(max_examples=60, deadline=None)
@given(yaw=yaws, pitch=pitches, fov=fovs, aspect=st.floats(0.2, 3.0), along=st.floats(-1.0, 1.0),
       edge=st.sampled_from(["left", "right", "top", "bottom"]))
def test_just_inside_an_edge_is_in_and_just_outside_is_out(yaw, pitch, fov, aspect, along, edge):
    right, up, forward = camera_rotation(yaw, pitch).T
    hx = np.tan(np.radians(fov) / 2)
    hy = hx * aspect

    def at(scale):  # a point on the edge's line, scaled out from the centre
        if edge in ("left", "right"):
            return forward + (1 if edge == "right" else -1) * scale * hx * right + along * hy * up
        return forward + (1 if edge == "top" else -1) * scale * hy * up + along * hx * right

    inside, outside = at(1 - 1e-6), at(1 + 1e-6)
    assert in_view(np.stack([inside]), yaw, pitch, fov, aspect)[0]
    assert not in_view(np.stack([outside]), yaw, pitch, fov, aspect)[0]


@settings(max_examples=10, deadline=None)
@given(yaw=st.floats(-180.0, 180.0), pitch=st.floats(-80.0, 80.0), fov=st.floats(30.0, 100.0))
def test_in_view_agrees_with_the_equirect_sampling_of_a_view(yaw, pitch, fov):
    # Paint the directions inside the view white on an equirectangular image, look at it through a wider view
    # with equirect_to_perspective (its own maps): white where in_view says, to the pixels along the edge.
    mask = in_view(equirect_directions(512, 1024).reshape(-1, 3), yaw, pitch, fov).reshape(512, 1024)
    image = np.repeat(mask[..., None] * np.uint8(255), 3, axis=2)
    wide = min(fov + 40.0, 150.0)
    seen = equirect_to_perspective(image, yaw, pitch, wide, 96, interpolation="nearest")[..., 0] > 127
    expected = in_view(view_directions(yaw, pitch, wide, 96, 96).reshape(-1, 3), yaw, pitch, fov).reshape(96, 96)
    assert expected.sum() > 100
    assert (seen != expected).mean() < 0.04


@settings(max_examples=60, deadline=None)
@given(yaw=st.floats(-180.0, 180.0), pitch=st.floats(-89.0, 89.0))
def test_direction_and_yaw_pitch_are_inverses(yaw, pitch):
    d = direction(yaw, pitch)
    assert np.linalg.norm(d) == pytest.approx(1.0)
    y, p = yaw_pitch(d * 3.0)
    assert float(p) == pytest.approx(pitch, abs=1e-9)
    assert (float(y) - yaw + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-7)
    assert in_view(d[None], yaw, pitch, 1.0)[0]


def test_views_straight_up_and_down_and_the_yaw_wrap():
    up, down = np.array([[0.0, 1.0, 0.0]]), np.array([[0.0, -1.0, 0.0]])
    for yaw in (-180.0, -37.0, 0.0, 90.0, 180.0):
        assert in_view(up, yaw, 90.0, 10.0)[0] and not in_view(up, yaw, -90.0, 170.0)[0]
        assert in_view(down, yaw, -90.0, 10.0)[0] and not in_view(down, yaw, 90.0, 170.0)[0]
    # the top face (yaw 0, pitch 90) is upright: its top edge is towards the back (-z), its right towards +x
    assert in_view(np.array([[0.9, 1.0, -0.9]]), 0.0, 90.0, 90.0)[0]
    assert not in_view(np.array([[1.1, 1.0, 0.0]]), 0.0, 90.0, 90.0)[0]
    # a yaw-90 view straight up is the top face turned a quarter: its right is -z, its top -x (half as high here)
    assert in_view(np.array([[0.0, 1.0, 0.99], [0.0, 1.0, -0.99], [-0.49, 1.0, 0.0]]), 90.0, 90.0, 90.0, 0.5).all()
    assert not in_view(np.array([[0.51, 1.0, 0.0], [-0.51, 1.0, 0.0]]), 90.0, 90.0, 90.0, aspect=0.5).any()
    # an object across the back seam: corners at yaw 170 and -170 are seen by yaw 180, -180 and 540 alike
    corners = np.stack([direction(y, p) for y, p in [(170, 5), (-170, 5), (-170, -5), (170, -5)]])
    for yaw in (180.0, -180.0, 540.0):
        assert contains_whole(corners, yaw, 0.0, 30.0)
    assert not contains_whole(corners, 0.0, 0.0, 170.0)
    assert not contains_whole(corners, 175.0, 0.0, 20.0)  # the -170 side sticks out


def test_every_direction_is_on_some_cube_face():
    d = np.random.default_rng(0).normal(size=(5000, 3))
    on = np.stack([in_view(d, *FACE_ANGLES[f], 90.0) for f in FACES])
    assert on.any(axis=0).all() and (on.sum(axis=0) == 1).mean() > 0.999


def quad(yaw, pitch, w, h):
    right, up, forward = camera_rotation(yaw, pitch).T
    a, b = np.tan(np.radians(w) / 2), np.tan(np.radians(h) / 2)
    return np.stack([forward - a * right + b * up, forward + a * right + b * up, forward + a * right - b * up,
                     forward - a * right - b * up])


@settings(max_examples=25, deadline=None)
@given(q=st.tuples(st.floats(-180, 180), st.floats(-80, 80), st.floats(10, 120), st.floats(10, 90)),
       v=st.tuples(st.floats(-180, 180), st.floats(-90, 90), st.floats(20, 140), st.floats(0.4, 2.0)))
def test_visible_fraction_matches_a_monte_carlo_count_on_the_quad(q, v):
    corners = quad(*q)
    s, t = np.random.default_rng(1).uniform(0, 1, (2, 20000))  # uniform over the (planar) quad
    points = corners[0] + s[:, None] * (corners[1] - corners[0]) + t[:, None] * (corners[3] - corners[0])
    counted = in_view(points, *v).mean()
    assert visible_fraction(corners, *v) == pytest.approx(counted, abs=0.015)
    assert contains_whole(corners, *v) == (visible_fraction(corners, *v) > 1 - 1e-9)


@settings(max_examples=25, deadline=None)
@given(q=st.tuples(st.floats(-180, 180), st.floats(-89, 89), st.floats(10, 150), st.floats(10, 150)))
def test_face_fractions_sum_to_one(q):
    shares = face_fractions(quad(*q))
    assert sum(shares.values()) == pytest.approx(1.0, abs=1e-9)
    assert all(0 < s <= 1 for s in shares.values())


def test_a_view_centred_on_a_quad_contains_it_iff_its_fov_covers_the_quad():
    corners = quad(45.0, 10.0, 60.0, 40.0)
    assert contains_whole(corners, 45.0, 10.0, 60.0 + 1e-6) and not contains_whole(corners, 45.0, 10.0, 59.9)
    assert not contains_whole(corners, 0.0, 0.0, 90.0) and not contains_whole(corners, 90.0, 0.0, 90.0)
    assert face_fractions(corners).keys() == {"front", "right"}


@pytest.mark.parametrize("call,match", [
    (lambda: in_view(np.zeros((2, 2)), 0, 0, 90), r"directions of shape \(2, 2\)"),
    (lambda: in_view(np.ones((2, 3)), 0, 0, 180), "fov_deg 180"),
    (lambda: in_view(np.ones((2, 3)), 0, 0, 90, aspect=0), "aspect 0"),
    (lambda: visible_fraction(np.ones((4, 3)), 0, 0, 90), "no area"),
])
def test_bad_input_is_a_parameter_error(call, match):
    with pytest.raises(ParameterError, match=match):
        call()
