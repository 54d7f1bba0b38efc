"""`omnieqa ingest` and `omnieqa project` end to end through the Typer app."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.episode import load_episode
from omnieqa.images import jpeg_reduction, read_image, write_image
from omnieqa.ingest import sheet_frames
from omnieqa.memory import ProjectionSettings
from omnieqa.projection import FACES, equirect_to_cubemap
from omnieqa.views import CandidateView, candidate_views, materialize

runner = CliRunner()


def test_ingest_writes_sheet_faces_and_summary(sample_episode_dir, tmp_path):
    out = tmp_path / "out"
    result = runner.invoke(app, ["ingest", str(sample_episode_dir), "--out", str(out), "--save-faces", "-q"])
    assert result.exit_code == 0, result.output
    assert f"contact sheet: {out / 'contact_sheet.png'}" in result.output
    summary = json.loads((out / "ingest.json").read_text())
    assert summary["frames"] == 5 and summary["views"] == 30 and summary["face_size"] == 256
    assert summary["view_ids"][:7] == [f"000000/{f}" for f in FACES] + ["000001/front"]
    sheet = read_image(out / "contact_sheet.png")
    assert sheet.shape[0] > 5 * 128 and sheet.shape[2] == 3
    frame = read_image(sample_episode_dir / "03_hotel_room.jpg")
    expected = equirect_to_cubemap(frame, 256)
    for face in FACES:
        assert np.array_equal(read_image(out / "faces" / f"000003_{face}.png"), expected[face])


def test_ingest_sheet_and_faces_follow_the_layout(sample_episode_dir, tmp_path):
    out = tmp_path / "out"
    layout = "views:y45p0f90,y0p-30f60"
    result = runner.invoke(app, ["ingest", str(sample_episode_dir), "--out", str(out), "--save-faces", "-q",
                                 "--face-size", "64", "--candidates", layout])
    assert result.exit_code == 0, result.output
    episode = load_episode(sample_episode_dir)
    views = candidate_views(episode, layout)
    assert json.loads((out / "ingest.json").read_text())["view_ids"] == [v.id for v in views]
    settings = ProjectionSettings(layout, 64)
    for view, expected in zip(views, materialize(episode, views, 64, decode_fov=settings.decode_fov)):
        saved = read_image(out / "faces" / f"{view.frame:06d}_{view.face}.png")
        assert np.array_equal(saved, expected), view.id  # the memory's pixels, decoded as it decodes them
    assert sorted(p.name for p in (out / "faces").iterdir())[:2] == ["000000_y0p-30f60.png", "000000_y45p0f90.png"]
    sheet = read_image(out / "contact_sheet.png")
    # a 256 px thumbnail and two 128 px view tiles (4 px gaps, 4 px margins), not six faces
    assert sheet.shape[1] == 256 + 2 * (4 + 128) + 2 * 4


def test_ingest_errors_exit_2_with_one_line(tmp_path):
    result = runner.invoke(app, ["ingest", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "no frames found" in result.output and str(tmp_path) in result.output
    write_image(tmp_path / "p.png", np.zeros((90, 160, 3), np.uint8))
    result = runner.invoke(app, ["ingest", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "not equirectangular" in result.output


def test_project_writes_six_faces(sample_episode_dir, tmp_path):
    src = sample_episode_dir / "04_bathroom.jpg"
    result = runner.invoke(app, ["project", str(src), "--out", str(tmp_path), "--face-size", "64"])
    assert result.exit_code == 0, result.output
    for face in FACES:
        assert read_image(tmp_path / f"04_bathroom_{face}.png").shape == (64, 64, 3)


def test_contact_sheet_rows_are_evenly_spaced():
    assert sheet_frames(5, 24) == {0, 1, 2, 3, 4}
    assert sheet_frames(170, 24) == set(np.round(np.linspace(0, 169, 24)).astype(int).tolist())
    assert len(sheet_frames(170, 24)) == 24 and {0, 169} <= sheet_frames(170, 24)


def test_view_ids_round_trip_and_materialize(sample_episode_dir):
    episode = load_episode(sample_episode_dir)
    views = candidate_views(episode, "cube")
    assert len(views) == 30 and views[8].id == "000001/back"
    assert all(CandidateView.parse(v.id) == v for v in views)
    assert CandidateView.parse("000007") == CandidateView(7) and CandidateView(7).id == "000007"
    chosen = [CandidateView(4, "left"), CandidateView(0, "top"), CandidateView(4, "front")]
    pixels = materialize(episode, chosen, 128)
    assert jpeg_reduction(1024, 128) == 2  # 128 px faces of 1024 px JPEG frames decode at half size
    for view, got in zip(chosen, pixels):
        expected = equirect_to_cubemap(read_image(episode[view.frame].path, reduce=2), 128)[view.face]
        assert np.array_equal(got, expected)
    assert materialize(episode, [CandidateView(2)], 128)[0].shape == (512, 1024, 3)
