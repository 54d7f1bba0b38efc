"""The seam-room episode: crops rendered where their corners say, objects straddling seams, its files and errors."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from omnieqa.episode import load_episode
from omnieqa.errors import FileError, ParameterError
from omnieqa.images import read_image
from omnieqa.projection import FACE_ANGLES, equirect_to_perspective, in_view
from omnieqa.projection.geometry import direction, equirect_directions, yaw_pitch
from omnieqa.render.check import psnr
from omnieqa.render.seams import (CROPS, KINDS, MAX_WIDTH_DEG, MIN_FACE_SHARE, load_seam_questions, overlaps, place,
                                  seam_episode, seam_layout)
from omnieqa.render.synthetic import PALETTE, PALETTE_NAMES

WIDTH = 512
RING8 = [(float(y), 0.0) for y in range(0, 360, 45)] + [(0.0, 90.0), (0.0, -90.0)]


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    out = tmp_path_factory.mktemp("seams") / "episode"
    return out, seam_episode(out, n_frames=2, seed=3, width=WIDTH)


def test_each_crop_is_rendered_where_its_corners_say(episode):
    out, questions = episode
    for q in questions:
        frame = read_image(out / f"{q.frame:05d}-rgb.png")
        crop = q.crop.cut()
        size = (round(32 * crop.shape[0] / crop.shape[1]), 32)
        small = cv2.resize(crop, size[::-1], interpolation=cv2.INTER_AREA)
        # the view with the object's own cone is the crop again; the same view 6 degrees off is not
        seen = psnr(small, equirect_to_perspective(frame, q.yaw_deg, q.pitch_deg, q.width_deg, size))
        off = psnr(small, equirect_to_perspective(frame, q.yaw_deg + 6, q.pitch_deg, q.width_deg, size))
        assert seen >= 27.0 and seen > off + 8.0, (q.name, seen, off)


def test_around_each_object_is_its_rooms_wall_colour(episode):
    out, questions = episode
    d = equirect_directions(WIDTH // 2, WIDTH).reshape(-1, 3)
    for frame in {q.frame for q in questions}:
        image = read_image(out / f"{frame:05d}-rgb.png").reshape(-1, 3).astype(np.float64)
        wall = np.abs(image - PALETTE[frame]).max(axis=1) <= 45  # the wall pattern's swing is 25 about its base
        objects = [q for q in questions if q.frame == frame]
        near = np.zeros(len(d), bool)
        for q in objects:
            ring = in_view(d, *q.cone(4.0)) & ~in_view(d, *q.cone(1.5))
            inside = in_view(d, *q.cone(-1.5))
            assert wall[ring].mean() > 0.97, (q.name, wall[ring].mean())
            assert wall[inside].mean() < 0.6, (q.name, wall[inside].mean())
            near |= in_view(d, *q.cone(1.5))
        assert wall[~near].mean() > 0.99


def test_objects_straddle_seams_and_a_centred_view_sees_them_whole(episode):
    _, questions = episode
    for q in questions:
        centre = direction(q.yaw_deg, q.pitch_deg)[None]
        home = [f for f, a in FACE_ANGLES.items() if in_view(centre, *a, 90.0)[0]]
        assert home and not any(q.contained_by(*FACE_ANGLES[f], 90.0) for f in home)
        assert len(q.faces) >= 2 and min(q.faces.values()) >= MIN_FACE_SHARE
        assert sum(q.faces.values()) == pytest.approx(1.0)
        fov = max(q.width_deg, q.height_deg)
        assert q.contained_by(q.yaw_deg, q.pitch_deg, fov + 0.5)
        assert not q.contained_by(q.yaw_deg, q.pitch_deg, fov - 0.5)
        assert q.seen_fraction(q.yaw_deg, q.pitch_deg, fov - 0.5) > 0.9
        assert q.seen_whole_by([(q.frame, q.yaw_deg, q.pitch_deg, fov + 0.5)])
        assert not q.seen_whole_by([(q.frame + 1, q.yaw_deg, q.pitch_deg, fov + 0.5)])  # another frame's view
        assert not q.seen_whole_by([(q.frame, *FACE_ANGLES[f], 90.0) for f in FACE_ANGLES])
        assert q.seen_whole_by([(q.frame, q.yaw_deg, q.pitch_deg, q.width_deg + 0.5, q.cone()[3])])


def test_default_episode_layout():
    frames, poses = seam_layout()
    questions = [q for f in frames for q in f]
    assert len(questions) == 24 and len(poses) == 6
    kinds = [q.name for q in questions]
    assert {k: kinds.count(k) for k in KINDS} == {k: 3 for k in KINDS}  # several of each kind
    assert len({q.question for q in questions}) == 24  # each question names one object
    assert all(40 <= q.width_deg <= 70 and len(q.faces) >= 2 and min(q.faces.values()) >= MIN_FACE_SHARE
               for q in questions)
    for objects in frames:
        assert len({q.name for q in objects}) == len(objects) == 4
        for a in objects:
            assert not any(overlaps(a, b) for b in objects if b is not a)
    # the evaluation can tell: no cube face holds any object whole, ring:8's views some but far from all
    assert not any(q.contained_by(*a, 90.0) for q in questions for a in FACE_ANGLES.values())
    ring8 = np.mean([any(q.contained_by(y, p, 90.0) for y, p in RING8) for q in questions])
    assert 0.1 <= ring8 <= 0.6
    yaws = np.array([q.yaw_deg for q in questions])
    assert np.mean(np.abs((yaws + 22.5) % 45 - 22.5) > 8) > 0.3  # many centres well off ring:8's yaws


@settings(max_examples=40, deadline=None)
@given(yaw=st.floats(-180, 180), pitch=st.floats(-80, 80), width=st.floats(5, 170),
       kind=st.sampled_from(KINDS))
def test_placed_corners_span_the_stated_angles(yaw, pitch, width, kind):
    crop = CROPS[kind][0]
    assume(crop.height_deg(width) <= MAX_WIDTH_DEG)  # a taller quad is refused (see the error cases below)
    q = place(kind, crop, 0, yaw, pitch, width, "blue")
    assert np.allclose(np.linalg.norm(q.corners, axis=1), 1.0)
    edges = [(q.corners[0] + q.corners[3]), (q.corners[1] + q.corners[2]),  # left and right edge midpoints
             (q.corners[0] + q.corners[1]), (q.corners[2] + q.corners[3])]  # top and bottom
    angle = lambda a, b: math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    assert angle(edges[0], edges[1]) == pytest.approx(width, abs=1e-6)
    assert angle(edges[2], edges[3]) == pytest.approx(q.height_deg, abs=1e-6)
    mid_yaw, mid_pitch = yaw_pitch(q.corners.sum(axis=0))
    assert float(mid_pitch) == pytest.approx(pitch, abs=1e-6)
    assert (float(mid_yaw) - yaw + 180) % 360 - 180 == pytest.approx(0, abs=1e-6)
    assert math.tan(math.radians(q.height_deg) / 2) == pytest.approx(crop.aspect * math.tan(math.radians(width) / 2))
    # the corners' points (on the quad's plane, q.distance ahead) stay inside the room: 1.5 m to the ceiling
    points = q.distance * q.corners / (q.corners @ direction(yaw, pitch))[:, None]
    assert np.linalg.norm(points, axis=1).max() < 1.5
    assert in_view(q.corners, *q.cone(1e-3)).all() and not in_view(q.corners, *q.cone(-1e-3)).any()


def test_the_cli_renders_the_same_frames_from_the_stored_scene_and_poses(episode, tmp_path):
    from typer.testing import CliRunner

    from omnieqa.cli import app

    out, _ = episode
    result = CliRunner().invoke(app, ["render", "scene", str(out / "scene" / "seam_rooms.glb"), "--poses",
                                      str(out / "scene" / "poses"), "--out", str(tmp_path), "--width", str(WIDTH)])
    assert result.exit_code == 0, result.output
    for k in range(2):
        np.testing.assert_array_equal(read_image(tmp_path / f"{k:05d}-rgb.png"), read_image(out / f"{k:05d}-rgb.png"))


def test_questions_file_loads_back_and_the_episode_loads(episode):
    out, questions = episode
    loaded = load_seam_questions(out)
    assert [q.to_json() for q in loaded] == [q.to_json() for q in questions]
    document = json.loads((out / "questions.json").read_text())
    assert document["questions"][0]["evidence"][0].startswith(f"{questions[0].frame:06d}/")
    assert {q.room for q in questions} == set(PALETTE_NAMES[:2])
    ep = load_episode(out)
    assert len(ep) == 2 and ep.kind == "equirect" and ep.size == (WIDTH, WIDTH // 2)
    assert all(f.pose is not None for f in ep.frames)
    assert (out / "scene" / "seam_rooms.glb").is_file() and len(list((out / "scene" / "poses").glob("*.txt"))) == 2
    assert seam_episode(out, n_frames=2, seed=3, width=WIDTH)[0].to_json() == questions[0].to_json()  # resumes


@pytest.mark.parametrize("call,error,match", [
    (lambda tmp: place("bed", CROPS["bed"][0], 0, 0.0, 0.0, 175.0, "blue"), ParameterError, "width_deg 175"),
    (lambda tmp: place("refrigerator", CROPS["refrigerator"][0], 0, 0.0, 0.0, 168.0, "blue"), ParameterError,
     "171 degrees high"),
    (lambda tmp: seam_layout(n_frames=9), ParameterError, "n_frames 9"),
    (lambda tmp: seam_layout(1, 0, 1)[0][0][0].cone(-40.0), ParameterError, "margin_deg -40"),
    (lambda tmp: seam_layout(objects_per_frame=6), ParameterError, "objects_per_frame 6"),
    (lambda tmp: load_seam_questions(tmp), FileError, "questions.json: not found"),
    (lambda tmp: seam_episode(tmp / "e", n_frames=1, width=64, samples=tmp), FileError, "sample panorama not found"),
    (lambda tmp: seam_episode(tmp / "e", n_frames=1, width=63), ParameterError, "--width must be an even"),
])
def test_bad_input_is_the_projects_error(tmp_path, call, error, match):
    with pytest.raises(error, match=match):
        call(tmp_path)


def test_a_folder_with_another_seam_episode_is_refused(tmp_path):
    seam_episode(tmp_path, n_frames=1, width=64, objects_per_frame=1)
    with pytest.raises(FileError, match="made with .*'seed': 0.* not .*'seed': 1"):
        seam_episode(tmp_path, n_frames=1, width=64, objects_per_frame=1, seed=1)
