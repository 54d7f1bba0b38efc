"""Decoding: conversion rules, reduced JPEG decoding, and an error naming the file for every bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from omnieqa.episode import Frame
from omnieqa.errors import ImageError
from omnieqa.images import image_size, jpeg_reduction, read_image, write_image
from omnieqa.views import frame_faces

from conftest import SAMPLE_EPISODE


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_png_round_trip_is_exact(tmp_path, rng):
    img = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)
    assert np.array_equal(read_image(write_image(tmp_path / "a.png", img)), img)
    assert image_size(tmp_path / "a.png") == (64, 32)


def test_sixteen_bit_is_rounded_over_257(tmp_path, rng):
    img16 = rng.integers(0, 65536, (8, 16, 3), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), img16)  # cv2 writes BGR: our reader must flip to RGB
    expected = np.rint(img16[..., ::-1] / 257.0).astype(np.uint8)
    assert np.array_equal(read_image(tmp_path / "d.png"), expected)


def test_grey_is_replicated_and_alpha_composited_over_black(tmp_path, rng):
    grey = rng.integers(0, 256, (8, 16), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    out = read_image(tmp_path / "g.png")
    assert out.shape == (8, 16, 3) and all(np.array_equal(out[..., c], grey) for c in range(3))
    bgra = rng.integers(0, 256, (8, 16, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    rgb = bgra[..., 2::-1].astype(np.float64)
    expected = np.floor(rgb * bgra[..., 3:] / 255.0 + 127 / 255.0).astype(np.uint8)
    assert np.abs(read_image(tmp_path / "a.png").astype(int) - expected).max() <= 1


def test_reduced_jpeg_decoding_matches_full_decode(tmp_path):
    src = SAMPLE_EPISODE / "01_bedroom.jpg"
    full = read_image(src)
    for factor in (2, 4):
        small = read_image(src, reduce=factor)
        assert small.shape == (full.shape[0] // factor, full.shape[1] // factor, 3)
        ref = cv2.resize(full, small.shape[1::-1], interpolation=cv2.INTER_AREA)
        assert np.abs(small.astype(int) - ref).mean() < 3.0
    png = write_image(tmp_path / "f.png", full)
    assert read_image(png, reduce=2).shape == (full.shape[0] // 2, full.shape[1] // 2, 3)


def test_jpeg_reduction_keeps_four_face_widths():
    assert jpeg_reduction(2048, 512) == 1
    assert jpeg_reduction(2048, 256) == 2
    assert jpeg_reduction(8192, 256) == 8
    assert jpeg_reduction(1024, 512) == 1


def test_missing_file(tmp_path):
    with pytest.raises(ImageError, match=r"nope\.png: file not found"):
        read_image(tmp_path / "nope.png")
    with pytest.raises(ImageError, match=r"nope\.png: file not found"):
        image_size(tmp_path / "nope.png")


def test_empty_file(tmp_path):
    (tmp_path / "e.jpg").write_bytes(b"")
    with pytest.raises(ImageError, match=r"e\.jpg: empty file"):
        read_image(tmp_path / "e.jpg")


def test_not_an_image(tmp_path):
    (tmp_path / "text.png").write_text("this is not a picture\n" * 20)
    with pytest.raises(ImageError, match=r"text\.png: not an image"):
        read_image(tmp_path / "text.png")
    with pytest.raises(ImageError, match=r"text\.png: not a readable image"):
        image_size(tmp_path / "text.png")


def test_truncated_png(tmp_path):
    data = (SAMPLE_EPISODE.parent.parent / "tests" / "data" / "labelled_faces_2048x1024.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match=r"cut\.png: truncated PNG"):
        read_image(tmp_path / "cut.png")


def test_truncated_jpeg(tmp_path):
    data = (SAMPLE_EPISODE / "01_bedroom.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(ImageError, match=r"cut\.jpg: truncated JPEG"):
        read_image(tmp_path / "cut.jpg")


def test_truncated_webp(tmp_path, rng):
    img = rng.integers(0, 256, (64, 128, 3), dtype=np.uint8)
    data = write_image(tmp_path / "w.webp", img).read_bytes()
    (tmp_path / "cut.webp").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageError, match=r"cut\.webp: truncated WEBP"):
        read_image(tmp_path / "cut.webp")


def test_corrupt_jpeg_body(tmp_path):
    data = bytearray((SAMPLE_EPISODE / "01_bedroom.jpg").read_bytes())
    data[4:200] = b"\x00" * 196  # destroy the headers after the start-of-image marker
    (tmp_path / "bad.jpg").write_bytes(bytes(data))
    with pytest.raises(ImageError, match=r"bad\.jpg: corrupt JPEG"):
        read_image(tmp_path / "bad.jpg")


def test_not_two_to_one_where_equirect_is_required(tmp_path):
    path = write_image(tmp_path / "wide.png", np.zeros((90, 160, 3), np.uint8))
    with pytest.raises(ImageError, match=r"wide\.png: is 160x90, not 2:1"):
        frame_faces(Frame(0, path), 32)


def test_jpeg_with_exif_thumbnail_is_complete(tmp_path):
    # An APP1 segment carrying a complete inner JPEG (a thumbnail with its own end marker) must not hide the
    # truncation of the main image, and must not make a complete file look truncated.
    main = (SAMPLE_EPISODE / "01_bedroom.jpg").read_bytes()
    thumb = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    payload = b"Exif\x00\x00" + thumb
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    with_thumb = main[:2] + app1 + main[2:]
    (tmp_path / "ok.jpg").write_bytes(with_thumb)
    assert read_image(tmp_path / "ok.jpg").shape == (512, 1024, 3)
    (tmp_path / "cut.jpg").write_bytes(with_thumb[: len(with_thumb) - 5000])
    with pytest.raises(ImageError, match="truncated JPEG"):
        read_image(tmp_path / "cut.jpg")
