"""Matroska/WebM projections FFmpeg cannot open, refused with our own line before PyAV sees the file, and Tracks
placed after the first Cluster, found through the SeekHead."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

av = pytest.importorskip("av", reason="the [recordings] extra is not installed")

from omnieqa.cli import app  # noqa: E402
from omnieqa.recordings.matroska import (CLUSTER, EBML, PROJECTION, PROJECTION_TYPE, SEEK, SEEK_HEAD,  # noqa: E402
                                         SEEK_ID, SEEK_POSITION, SEGMENT, TRACK_ENTRY, TRACKS, VIDEO, Projection,
                                         projections)

from test_recordings_video import encode, held, panoramas, with_projection_element  # noqa: E402,F401

runner = CliRunner()


def _refused_before_pyav(monkeypatch, path, command: str) -> str:
    """The output of `omnieqa <command> <path>`, asserted to be one error line with exit 2, while av.open fails
    the test if it is called."""
    def must_not_open(*args, **kwargs):
        raise AssertionError(f"av.open called on {args}")

    monkeypatch.setattr(av, "open", must_not_open)
    result = runner.invoke(app, [command, str(path)])
    monkeypatch.undo()
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    return result.output


@pytest.mark.parametrize("code, private, message", [
    (2, b"", "declares a cubemap projection (Matroska ProjectionType 2) without the 12 bytes of ProjectionPrivate "
             "that give its layout, so FFmpeg cannot open it; only equirectangular 360 videos can be read (export "
             "it as equirectangular from the camera's software)"),
    (2, bytes(3), "declares a cubemap projection (Matroska ProjectionType 2) without the 12 bytes of"),
    (1, bytes(5), "declares an equirectangular projection (Matroska ProjectionType 1) whose ProjectionPrivate is "
                  "5 bytes, not the 20 of its crop bounds, so FFmpeg cannot open it"),
])
def test_a_projection_ffmpeg_cannot_open_is_our_one_line(panoramas, tmp_path, monkeypatch, code, private, message):
    """FFmpeg refuses these files with its own 'Invalid data'; we name the file and what is wrong in it first."""
    plain = encode(tmp_path / "plain.mkv", *held(panoramas[:2])).read_bytes()
    path = tmp_path / "walk.mkv"
    path.write_bytes(with_projection_element(plain, code, private=private))
    with pytest.raises(av.error.InvalidDataError):  # what a user saw before: FFmpeg's words, not the reason
        av.open(str(path))
    for command in ("inspect", "ingest"):
        assert _refused_before_pyav(monkeypatch, path, command).startswith(f"error: {path}: {message}")


def test_the_projections_ffmpeg_opens_are_still_read(panoramas, tmp_path):
    """An equirectangular Projection with no ProjectionPrivate or with the 20 bytes of its crop bounds passes."""
    plain = encode(tmp_path / "plain.mkv", *held(panoramas[:2])).read_bytes()
    for private in (b"", bytes(20)):
        path = tmp_path / f"equi{len(private)}.mkv"
        path.write_bytes(with_projection_element(plain, 1, private=private))
        assert projections(path) == [Projection(1, len(private))]
        result = runner.invoke(app, ["inspect", str(path)])
        assert result.exit_code == 0, result.output


def _element(element: int, body: bytes) -> bytes:
    """One EBML element: its id's bytes (with their length marker, as the constants hold them), its size as an
    8-byte variable-length integer, its body."""
    return element.to_bytes((element.bit_length() + 7) // 8, "big") + (1 << 56 | len(body)).to_bytes(8, "big") + body


def _late_tracks(projection_type: int, seek: str | None) -> bytes:
    """A Matroska file whose Tracks (one video track declaring `projection_type`) come after its Cluster, as
    RFC 9559 allows; `seek`: what its SeekHead, before the Cluster, says of Tracks ("tracks": where they are,
    "cluster": the Cluster's offset, a damaged entry; None: no SeekHead)."""
    video = _element(0xB0, (256).to_bytes(2, "big")) + _element(0xBA, (128).to_bytes(2, "big")) + \
        _element(PROJECTION, _element(PROJECTION_TYPE, bytes([projection_type])))
    tracks = _element(TRACKS, _element(TRACK_ENTRY, _element(0xD7, b"\x01") + _element(0x83, b"\x01") +
                                       _element(VIDEO, video)))
    info = _element(0x1549A966, _element(0x2AD7B1, (1_000_000).to_bytes(3, "big")))
    cluster = _element(CLUSTER, _element(0xE7, b"\x00"))

    def seek_head(position: int) -> bytes:
        return _element(SEEK_HEAD, _element(SEEK, _element(SEEK_ID, TRACKS.to_bytes(4, "big")) +
                                            _element(SEEK_POSITION, position.to_bytes(8, "big"))))

    head = b"" if seek is None else seek_head(0)  # its size does not depend on the position it holds
    at = {"tracks": len(head) + len(info) + len(cluster), "cluster": len(head) + len(info)}
    head = b"" if seek is None else seek_head(at[seek])
    return _element(EBML, _element(0x4282, b"matroska")) + _element(SEGMENT, head + info + cluster + tracks)


def test_tracks_after_the_first_cluster_are_found_through_the_seek_head(tmp_path, monkeypatch):
    for seek, expected in (("tracks", [Projection(3)]), ("cluster", []), (None, [])):
        path = tmp_path / f"late-{seek}.mkv"
        path.write_bytes(_late_tracks(3, seek))
        assert projections(path) == expected, seek
    output = _refused_before_pyav(monkeypatch, tmp_path / "late-tracks.mkv", "inspect")
    assert "late-tracks.mkv: declares a mesh projection (Matroska ProjectionType 3, how YouTube's" in output
