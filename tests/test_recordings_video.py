"""Video recordings as episodes: real files written by PyAV (H.264, or MPEG-4 where PyAV's FFmpeg has no x264)
from known panoramas, sampled by presentation time, extracted once, and refused with one line when unusable."""

from __future__ import annotations

import json
import shutil
import struct
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

av = pytest.importorskip("av", reason="the [recordings] extra is not installed")

from conftest import SAMPLE_EPISODE  # noqa: E402
from omnieqa.cli import app  # noqa: E402
from omnieqa.episode import load_episode  # noqa: E402
from omnieqa.errors import EpisodeError  # noqa: E402
from omnieqa.images import read_image  # noqa: E402
from omnieqa.recordings import RecordingOptions, load_recording  # noqa: E402
from omnieqa.recordings.matroska import Projection, projections  # noqa: E402
from omnieqa.recordings.video import iter_video_frames  # noqa: E402

runner = CliRunner()
SIZE = (256, 128)
CODEC = "libx264" if "libx264" in av.codecs_available else "mpeg4"


@pytest.fixture(scope="module")
def panoramas() -> list[np.ndarray]:
    """The sample episode's five panoramas at 256x128, uint8 RGB."""
    return [cv2.resize(read_image(p), SIZE, interpolation=cv2.INTER_AREA) for p in sorted(SAMPLE_EPISODE.glob("*.jpg"))]


def encode(path: Path, frames: list[np.ndarray], pts_ms: list[int], faststart: bool = True,
           preset: str = "ultrafast") -> Path:
    """Write `frames` (uint8 RGB) as a video shown at `pts_ms` (milliseconds), at high quality (x264 crf 10 in
    4:4:4, or MPEG-4 at qscale 1; a .webm file: lossless VP9); x264's `superfast` preset adds B-frames,
    `ultrafast` has none."""
    h, w = frames[0].shape[:2]
    options = {"movflags": "+faststart"} if faststart and path.suffix == ".mp4" else {}
    codec = "libvpx-vp9" if path.suffix == ".webm" else CODEC
    with av.open(str(path), "w", options=options) as container:
        stream = container.add_stream(codec, rate=10)
        stream.width, stream.height = w, h
        if codec == "libvpx-vp9":
            stream.pix_fmt, stream.options = "yuv444p", {"lossless": "1", "deadline": "realtime", "cpu-used": "8"}
        elif codec == "libx264":
            stream.pix_fmt, stream.options = "yuv444p", {"crf": "10", "preset": preset}
        else:
            stream.pix_fmt, stream.options = "yuv420p", {"qscale": "1"}
        stream.codec_context.time_base = Fraction(1, 1000)
        for image, pts in zip(frames, pts_ms):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = pts, Fraction(1, 1000)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def held(panoramas, each: int = 10) -> tuple[list[np.ndarray], list[int]]:
    """Each panorama held for `each` frames at 10 fps: (frames, pts in ms)."""
    frames = [p for p in panoramas for _ in range(each)]
    return frames, [100 * i for i in range(len(frames))]


@pytest.mark.parametrize("suffix", [".mp4", ".mkv", ".webm"])
def test_decoded_frames_match_their_sources_at_one_per_second(panoramas, tmp_path, suffix):
    if suffix == ".webm" and "libvpx-vp9" not in av.codecs_available:
        pytest.skip("PyAV's FFmpeg has no VP9 encoder")
    video = encode(tmp_path / f"walk{suffix}", *held(panoramas))
    episode = load_episode(video, cache_dir=tmp_path / "cache")
    assert [f.timestamp for f in episode] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert episode.kind == "equirect" and episode.size == SIZE and episode.name == "walk"
    for frame, source in zip(episode, panoramas):
        assert frame.path.is_relative_to(tmp_path / "cache" / "recordings")
        assert psnr(read_image(frame.path), source) >= 35


def on_screen(pts: list[float], end: float, fps: float) -> list[float]:
    """Reference: for t = t0, t0 + 1/fps, ... before the video's end, the last pts <= t, each taken once."""
    grid = [pts[0] + k / fps for k in range(int((end - pts[0]) * fps) + 2) if pts[0] + k / fps < end - 1e-9]
    return sorted({max(p for p in pts if p <= t + 1e-9) for t in grid})


@pytest.mark.parametrize("fps", [1.0, 2.5])
def test_a_variable_frame_rate_file_is_sampled_by_presentation_time(panoramas, tmp_path, fps):
    pts_ms = [0, 100, 1300, 1400, 2950, 3000]
    sources = [np.roll(panoramas[i % 5], 40 * i, axis=1) for i in range(len(pts_ms))]
    video = encode(tmp_path / "vfr.mp4", sources, pts_ms)
    taken = list(iter_video_frames(video, fps))
    with av.open(str(video)) as container:  # the end as the file declares it: the last frame's end
        end = container.duration / 1e6
    expected = on_screen([p / 1000 for p in pts_ms], end, fps)
    assert [f.timestamp for f in taken] == pytest.approx(expected)
    for frame in taken:  # each is the picture shown at its pts
        source = sources[pts_ms.index(round(frame.timestamp * 1000))]
        assert psnr(frame.image, source) >= 35
    listed = runner.invoke(app, ["inspect", str(video), "--fps", str(fps), "--json"])
    assert listed.exit_code == 0, listed.output
    info = json.loads(listed.stdout)
    assert [f["timestamp"] for f in info["frames"]] == pytest.approx(expected)
    assert all(f["pose"] is None for f in info["frames"])
    assert info["streams"][0]["width"] == 256 and info["streams"][0]["height"] == 128


def test_frames_skipped_by_the_decoder_change_nothing(panoramas, tmp_path, monkeypatch):
    """A panned 30 fps video with B-frames: the frames taken at 7 fps (a grid off the frame times) are exactly
    those of decoding every frame and choosing by pts, though some frames were never decoded."""
    from omnieqa.recordings import video as video_module

    decoded, sampled = [], video_module._sampled

    def counting(frames, fps):
        return sampled((decoded.append(f) or f for f in frames), fps)

    monkeypatch.setattr(video_module, "_sampled", counting)
    frames = [np.roll(panoramas[i // 15], 9 * i, axis=1) for i in range(45)]
    video = encode(tmp_path / "pan.mp4", frames, [round(1000 * i / 30) for i in range(45)], preset="superfast")
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        every = [(float(f.pts * stream.time_base), f.to_ndarray(format="rgb24")) for f in container.decode(stream)]
        end = container.duration / 1e6
    taken = list(iter_video_frames(video, 7.0))
    expected = on_screen([t for t, _ in every], end, 7.0)
    assert [f.timestamp for f in taken] == pytest.approx(expected)
    assert len(decoded) < len(every)  # the decoder skipped some frames
    pixels = dict(every)
    for frame in taken:
        assert np.array_equal(frame.image, pixels[min(pixels, key=lambda t: abs(t - frame.timestamp))])


def test_inspect_prints_streams_and_frames(panoramas, tmp_path):
    video = encode(tmp_path / "walk.mp4", *held(panoramas[:2]))
    shown = runner.invoke(app, ["inspect", str(video), "--fps", "2"])
    assert shown.exit_code == 0, shown.output
    assert "256x128, 10.0 fps, 20 frames" in shown.output and "2.000 s" in shown.output
    assert "4 frames at 2.0 fps" in shown.output and "1.500" in shown.output


def test_select_on_a_video_equals_select_on_a_folder_of_its_frames(panoramas, tmp_path, seed_lite):
    video = encode(tmp_path / "walk.mp4", *held(panoramas, each=5))
    args = ["Where is the bed?", "--model", "lite", "--face-size", "32", "--json", "--scores", "-q"]
    c1, c2 = seed_lite(tmp_path / "c1"), seed_lite(tmp_path / "c2")  # lite's exports, made once per session
    on_video = runner.invoke(app, ["select", str(video), *args, "--fps", "2", "--cache", str(c1)])
    assert on_video.exit_code == 0, on_video.output
    folder = tmp_path / "frames"
    folder.mkdir()
    episode = load_recording(video, RecordingOptions(fps=2), c1)
    for frame in episode:
        shutil.copy(frame.path, folder / f"{frame.index:04d}.png")
    on_folder = runner.invoke(app, ["select", str(folder), *args, "--cache", str(c2)])
    assert on_folder.exit_code == 0, on_folder.output
    video_json, folder_json = json.loads(on_video.stdout), json.loads(on_folder.stdout)
    assert len(episode) == 5
    assert video_json["selected"] == folder_json["selected"]
    assert video_json["candidates"] == folder_json["candidates"]


def test_a_second_ingest_encodes_nothing_and_a_denser_grid_reuses_frames(panoramas, tmp_path, seed_lite):
    video = encode(tmp_path / "walk.mp4", *held(panoramas[:3]))
    args = ["ingest", str(video), "--model", "lite", "--face-size", "32", "--cache",
            str(seed_lite(tmp_path / "cache")), "-q"]
    first = runner.invoke(app, [*args, "--out", str(tmp_path / "o1")])
    assert first.exit_code == 0, first.output
    assert "encoded 3 frames" in first.output
    pngs = {p: p.stat().st_ino for p in (tmp_path / "cache" / "recordings").rglob("*.png")}
    second = runner.invoke(app, [*args, "--out", str(tmp_path / "o2")])
    assert second.exit_code == 0, second.output
    assert "encoded 0 frames" in second.output
    denser = runner.invoke(app, [*args, "--out", str(tmp_path / "o3"), "--fps", "2"])
    assert denser.exit_code == 0, denser.output
    assert "encoded 3 frames" in denser.output  # only t = 0.5, 1.5, 2.5 are new
    assert all(p.stat().st_ino == inode for p, inode in pngs.items())  # the shared frames were not rewritten


def test_a_killed_extraction_resumes_with_the_frames_it_wrote(panoramas, tmp_path):
    import subprocess

    from omnieqa.store import files

    video = encode(tmp_path / "walk.mp4", *held(panoramas[:3]))
    cache = tmp_path / "cache"
    first = load_recording(video, cache_dir=cache)
    index = next((cache / "recordings").rglob("frames-*.json"))
    kept = {f.path: f.path.stat().st_ino for f in first.frames[:2]}
    # as a writer killed after two frames leaves it: no index, one frame missing, its temporary file behind
    index.unlink()
    first.frames[2].path.unlink()
    dead = subprocess.Popen(["true"])
    dead.wait()
    orphan = first.frames[2].path.with_name(f".{first.frames[2].path.name}.w{dead.pid}@{files._host()}.x.tmp")
    orphan.write_bytes(b"torn")
    again = load_recording(video, cache_dir=cache)
    assert [f.path for f in again] == [f.path for f in first] and index.is_file()
    assert all(path.stat().st_ino == inode for path, inode in kept.items())  # not written again
    assert psnr(read_image(again.frames[2].path), panoramas[2]) >= 35 and not orphan.exists()


def test_stereo_top_bottom_takes_the_top_eye(panoramas, tmp_path):
    stacked = [np.vstack([p, np.roll(p, 64, axis=1)]) for p in panoramas[:2]]  # 256x256: top and bottom eye
    video = encode(tmp_path / "stereo.mp4", *held(stacked))
    episode = load_recording(video, RecordingOptions(stereo="top-bottom"), tmp_path / "cache")
    assert episode.size == SIZE and len(episode) == 2
    for frame, source in zip(episode, panoramas):
        assert psnr(read_image(frame.path), source) >= 35
    refused = runner.invoke(app, ["inspect", str(video)])
    assert refused.exit_code == 2
    assert refused.output.strip() == (f"error: {video}: is 256x256, not 2:1 as an equirectangular video must be (a "
                                      "top-bottom stereo 360 video: pass --stereo top-bottom)")


def test_a_video_that_is_not_2_to_1_is_one_line_and_writes_nothing(panoramas, tmp_path):
    video = encode(tmp_path / "wide.mp4", [cv2.resize(p, (320, 128)) for p in panoramas[:2]], [0, 1000])
    cache = tmp_path / "cache"
    result = runner.invoke(app, ["ingest", str(video), "--model", "lite", "--cache", str(cache),
                                 "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert result.output.strip() == f"error: {video}: is 320x128, not 2:1 as an equirectangular video must be"
    assert not cache.exists() and not (tmp_path / "out").exists()


def test_a_truncated_video_says_where_it_stopped_and_keeps_what_came_before(panoramas, tmp_path):
    whole = encode(tmp_path / "whole.mp4", *held(panoramas))
    data = whole.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    taken = []
    with pytest.raises(EpisodeError, match=r"is truncated or damaged: demuxing stopped at t=\d+\.\d{3} s after "
                                           r"\d+ frames of the 5\.000 s its header declares") as caught:
        for frame in iter_video_frames(cut, 1.0):
            taken.append(frame)
    stopped = float(str(caught.value).split("t=")[1].split(" s")[0])
    assert 0 < len(taken) and taken[-1].timestamp <= stopped < 5.0
    for frame in taken:  # the frames before the damage are the sources
        assert psnr(frame.image, panoramas[round(frame.timestamp)]) >= 35
    cache = tmp_path / "cache"
    result = runner.invoke(app, ["select", str(cut), "q?", "--model", "lite", "--cache", str(cache)])
    assert result.exit_code == 2 and result.output.count("\n") == 1
    assert "is truncated or damaged: demuxing stopped at t=" in result.output
    assert not list(cache.rglob("frames-*.json"))  # no index: the episode was not half-made
    unindexed = encode(tmp_path / "unindexed.mp4", *held(panoramas), faststart=False).read_bytes()
    cut.write_bytes(unindexed[: len(unindexed) // 2])  # a camera's file cut before its index was written
    result = runner.invoke(app, ["inspect", str(cut)])
    assert result.exit_code == 2 and result.output.strip() == (
        f"error: {cut}: is truncated: it holds frames (an mdat box) but not the index that is written after them "
        "(the moov box), so no frame can be read")


def _box(tag: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", 8 + len(payload)) + tag + payload


def with_spherical_box(data: bytes, projection: bytes) -> bytes:
    """An MP4 (moov after mdat) with Google's spherical video V2 box `sv3d` appended to its first video sample
    entry, declaring `projection` (b"equi" or b"cbmp"); every enclosing box's size grows to hold it."""
    fields = struct.pack(">II", 0, 0) if projection == b"cbmp" else struct.pack(">IIII", 0, 0, 0, 0)
    sv3d = _box(b"sv3d", _box(b"svhd", b"\0\0\0\0omnieqa\0") + _box(b"proj", _box(b"prhd", b"\0" * 16) +
                                                                    _box(projection, b"\0\0\0\0" + fields)))
    header = {b"stsd": 8, b"avc1": 78, b"mp4v": 78}  # bytes between a box's header and its first child
    offsets, start, end = [], 0, len(data)
    for names in ([b"moov"], [b"trak"], [b"mdia"], [b"minf"], [b"stbl"], [b"stsd"], [b"avc1", b"mp4v"]):
        pos = start
        while struct.unpack(">I4s", data[pos:pos + 8])[1] not in names:
            pos += struct.unpack(">I", data[pos:pos + 4])[0]
        size, tag = struct.unpack(">I4s", data[pos:pos + 8])
        offsets.append(pos)
        start, end = pos + 8 + header.get(tag, 0), pos + size
    out = bytearray(data[:end] + sv3d + data[end:])
    for pos in offsets:
        struct.pack_into(">I", out, pos, struct.unpack(">I", out[pos:pos + 4])[0] + len(sv3d))
    return bytes(out)


def test_spherical_metadata_refuses_a_cubemap_by_name(panoramas, tmp_path):
    plain = encode(tmp_path / "plain.mp4", *held(panoramas[:2]), faststart=False).read_bytes()
    cubemap, equirect = tmp_path / "cubemap.mp4", tmp_path / "equirect.mp4"
    cubemap.write_bytes(with_spherical_box(plain, b"cbmp"))
    equirect.write_bytes(with_spherical_box(plain, b"equi"))
    refused = runner.invoke(app, ["inspect", str(cubemap)])
    assert refused.exit_code == 2 and refused.output.count("\n") == 1
    assert "declares a cubemap projection in its spherical metadata" in refused.output
    accepted = runner.invoke(app, ["inspect", str(equirect), "--json"])
    assert accepted.exit_code == 0, accepted.output
    assert json.loads(accepted.stdout)["projection"] == "equirectangular"
    assert len(json.loads(accepted.stdout)["frames"]) == 2


def test_a_mesh_projection_eac_is_refused_by_name_though_ffmpeg_does_not_read_it(panoramas, tmp_path):
    plain = encode(tmp_path / "plain.mp4", *held(panoramas[:2]), faststart=False).read_bytes()
    eac = tmp_path / "eac.mp4"
    eac.write_bytes(with_spherical_box(plain, b"mshp"))
    cache = tmp_path / "cache"
    for command in (["inspect", str(eac)], ["ingest", str(eac), "--model", "lite", "--cache", str(cache)]):
        refused = runner.invoke(app, command)
        assert refused.exit_code == 2 and refused.output.count("\n") == 1, refused.output
        assert "eac.mp4: declares a mesh projection (sv3d mshp, how YouTube's equi-angular cubemap EAC" in \
            refused.output
    assert not cache.exists()


def _vint(data: bytes, pos: int) -> tuple[int, int]:
    """(value without its length marker, length in bytes) of the EBML variable-length integer at data[pos]."""
    length = 9 - data[pos].bit_length()
    return int.from_bytes(data[pos:pos + length], "big") & ((1 << 7 * length) - 1), length


def with_projection_element(data: bytes, projection_type: int, unknown_segment: bool = False,
                            private: bytes | None = None) -> bytes:
    """A Matroska/WebM file with a Projection element (ProjectionType `projection_type`: 1 equirectangular,
    2 cubemap, 3 mesh) appended to its first video
    track's Video element; the sizes of Video, TrackEntry, Tracks and Segment grow to hold it, each in its own
    number of bytes. `unknown_segment`: the Segment's size is then written as unknown (all ones), as a live
    recorder writes it. `private`: the ProjectionPrivate's bytes (b"": none); by default a cubemap's 12 (version,
    flags, layout, padding, all 0), without which FFmpeg refuses to open the file, and none for the others."""
    if private is None:
        private = bytes(12) if projection_type == 2 else b""
    private = bytes([0x76, 0x72, 0x80 | len(private)]) + private if private else b""
    body = bytes([0x76, 0x71, 0x81, projection_type]) + private
    projection = bytes([0x76, 0x70, 0x80 | len(body)]) + body
    pos, enclosing = 0, []  # (offset of the size, its length, the size) of each enclosing master element
    for wanted in (0x18538067, 0x1654AE6B, 0xAE, 0xE0):  # Segment, Tracks, TrackEntry, Video
        while True:
            id_length = 9 - data[pos].bit_length()
            size, size_length = _vint(data, pos + id_length)
            if int.from_bytes(data[pos:pos + id_length], "big") == wanted:
                break
            pos += id_length + size_length + size
        enclosing.append((pos + id_length, size_length, size))
        pos += id_length + size_length
    end = pos + enclosing[-1][2]
    out = bytearray(data[:end] + projection + data[end:])
    for at, length, size in enclosing:
        assert size + len(projection) < (1 << 7 * length) - 1, "the size no longer fits its bytes"
        out[at:at + length] = ((size + len(projection)) | 1 << 7 * length).to_bytes(length, "big")
    if unknown_segment:
        at, length, _ = enclosing[0]
        out[at:at + length] = ((1 << 8 * length) - 1 >> length - 1).to_bytes(length, "big")
    return bytes(out)


@pytest.mark.parametrize("suffix, unknown_segment", [(".mkv", False), (".mkv", True), (".webm", False)])
def test_a_matroska_mesh_or_cubemap_projection_is_refused_and_equirectangular_passes(panoramas, tmp_path, suffix,
                                                                                      unknown_segment):
    if suffix == ".webm" and "libvpx-vp9" not in av.codecs_available:
        pytest.skip("PyAV's FFmpeg has no VP9 encoder")
    plain = encode(tmp_path / f"plain{suffix}", *held(panoramas[:2])).read_bytes()
    files = {code: tmp_path / f"type{code}{suffix}" for code in (1, 2, 3)}
    for code, path in files.items():
        path.write_bytes(with_projection_element(plain, code, unknown_segment))
    cache = tmp_path / "cache"
    mesh = "mesh projection (Matroska ProjectionType 3, how YouTube's equi-angular cubemap EAC is stored)"
    for code, name in ((3, mesh), (2, "cubemap projection (Matroska ProjectionType 2)")):
        for command in (["inspect", str(files[code])], ["ingest", str(files[code]), "--model", "lite", "--cache",
                                                         str(cache)]):
            refused = runner.invoke(app, command)
            assert refused.exit_code == 2 and refused.output == (
                f"error: {files[code]}: declares a {name} in its spherical metadata; only equirectangular 360 videos "
                "can be read (convert it, e.g. with FFmpeg's v360 filter)\n")
    assert not cache.exists()
    accepted = runner.invoke(app, ["inspect", str(files[1]), "--json"])
    assert accepted.exit_code == 0, accepted.output
    assert json.loads(accepted.stdout)["projection"] == "equirectangular"  # FFmpeg read the inserted element
    assert len(json.loads(accepted.stdout)["frames"]) == 2


def test_the_matroska_reader_finds_the_projection_type_before_the_first_cluster(panoramas, tmp_path):
    plain = encode(tmp_path / "plain.mkv", *held(panoramas[:2])).read_bytes()
    mesh = with_projection_element(plain, 3, unknown_segment=True)
    cluster = mesh.index(bytes.fromhex("1F43B675"))
    for name, data, expected in (("plain.mkv", plain, []), ("mesh.mkv", mesh, [Projection(3)]),
                                 ("cut.mkv", mesh[:cluster + 40], [Projection(3)]),  # cut in its first Cluster
                                 ("mesh.mp4", with_spherical_box(encode(tmp_path / "a.mp4", *held(panoramas[:1]),
                                                                        faststart=False).read_bytes(), b"mshp"), [])):
        (tmp_path / name).write_bytes(data)
        assert projections(tmp_path / name) == expected, name


def test_bad_recording_options_are_one_line(panoramas, tmp_path):
    video = encode(tmp_path / "walk.mp4", *held(panoramas[:1]))
    (tmp_path / "notes.mp4").write_text("not a video")
    for args, message in (([str(video), "--fps", "0"], "--fps must be a positive number"),
                          ([str(video), "--stereo", "side"], "--stereo 'side': expected one of mono, top-bottom"),
                          ([str(tmp_path / "notes.mp4")], "notes.mp4: cannot be read as a video (")):
        result = runner.invoke(app, ["inspect", *args])
        assert result.exit_code == 2 and message in result.output and result.output.count("\n") == 1


def test_the_service_opens_a_video(panoramas, tmp_path):
    pytest.importorskip("fastapi", reason="the [serve] extra is not installed")
    from fastapi.testclient import TestClient

    from omnieqa.models import load_model
    from omnieqa.service import ServeConfig, Service, create_app

    data = tmp_path / "data"
    data.mkdir()
    video = encode(data / "walk.mp4", *held(panoramas[:3]))
    service = Service(ServeConfig(model="lite", cache=tmp_path / "cache", data=(data,)), model=load_model("lite"))
    with TestClient(create_app(service, None, 1 << 20)) as client:
        opened = client.post("/episodes/open", json={"path": str(video)})
    assert opened.status_code == 201, opened.text
    assert opened.json()["id"] == "walk" and opened.json()["frames_stored"] == 3
    assert all(f.path.is_relative_to(tmp_path / "cache" / "recordings") for f in service.stores["walk"].frames)


def test_inspect_and_select_take_a_bag(panoramas, tmp_path, seed_lite):
    """A bag through the same path as a video (its reader is omnieqa.recordings.rosbag): inspect lists its topics
    and each frame's pose, and select on it equals select on a folder of its frames."""
    pytest.importorskip("omnieqa.recordings.rosbag", reason="the ROS bag reader is not in this checkout")
    bag_writers = pytest.importorskip("bag_writers", reason="the bag test writers are not in this checkout")
    S = 1_000_000_000
    with bag_writers.BagWriter(tmp_path, "mcap") as bag:
        for i in range(6):
            stamp = 1_700_000_000 * S + i * S // 2
            pose = bag_writers.rigid(0.0, (0.5 * i, 0.0, 1.0))
            bag.write("/tf", stamp, bag.tf(stamp, [("map", "camera", pose)]))
            bag.write("/cam", stamp, bag.compressed(stamp, np.roll(panoramas[i % 5], 11 * i, axis=1), "png"))
    listed = runner.invoke(app, ["inspect", str(bag.path), "--json"])
    assert listed.exit_code == 0, listed.output
    info = json.loads(listed.stdout)
    assert [(t["name"], t["count"]) for t in info["topics"]] == [("/cam", 6), ("/tf", 6)]
    assert [f["timestamp"] - 1_700_000_000 for f in info["frames"]] == pytest.approx([0.0, 1.0, 2.0])
    # ROS x forward 0.5 m per frame, z up 1 m: in the episode convention -z and +y
    positions = np.array([np.reshape(f["pose"], (4, 4))[:3, 3] for f in info["frames"]])
    assert np.allclose(positions, [[0.0, 1.0, 0.0], [0.0, 1.0, -1.0], [0.0, 1.0, -2.0]], atol=1e-9)
    args = ["Where is the bed?", "--model", "lite", "--face-size", "32", "--json", "--scores", "-q"]
    c1, c2 = seed_lite(tmp_path / "c1"), seed_lite(tmp_path / "c2")  # lite's exports, made once per session
    on_bag = runner.invoke(app, ["select", str(bag.path), *args, "--cache", str(c1)])
    assert on_bag.exit_code == 0, on_bag.output
    folder = tmp_path / "frames"
    folder.mkdir()
    for frame in load_recording(bag.path, cache_dir=c1):
        shutil.copy(frame.path, folder / f"{frame.index:04d}.png")
    on_folder = runner.invoke(app, ["select", str(folder), *args, "--cache", str(c2)])
    assert json.loads(on_bag.stdout)["candidates"] == json.loads(on_folder.stdout)["candidates"]


def test_eval_run_takes_an_episode_that_is_a_video_as_the_folder_of_its_frames(panoramas, tmp_path, seed_lite):
    """A frames root may hold an episode as `<episode history>.mp4`: its predictions are those of the folder of the
    frames it samples, and the run's check counts it as present."""
    from omnieqa.testing import make_tiny_qwen_vl

    history = "hm3d-v0/000-hm3d-walk"
    (tmp_path / "videos" / "hm3d-v0").mkdir(parents=True)
    video = encode(tmp_path / "videos" / "hm3d-v0" / "000-hm3d-walk.mp4", *held(panoramas[:3]))
    folder = tmp_path / "folders" / history
    folder.mkdir(parents=True)
    sampled = load_recording(video, cache_dir=seed_lite(tmp_path / "cache"))
    for frame in sampled.frames:  # the very files the recording extracted, so the memory knows them as the same
        shutil.copy(frame.path, folder / f"{frame.index:05d}.png")
    questions = tmp_path / "questions.json"
    questions.write_text(json.dumps([{"question": q, "answer": "x", "category": "object recognition",
                                      "question_id": f"q{i}", "episode_history": history}
                                     for i, q in enumerate(["Where is the bed?", "What colour is the sofa?"])]))
    qwen = make_tiny_qwen_vl(tmp_path / "qwen")
    records = {}
    for root in ("videos", "folders"):
        out = tmp_path / f"{root}.jsonl"
        result = runner.invoke(app, ["eval", "run", "--frames-root", str(tmp_path / root), "--questions",
                                     str(questions), "--answerer", f"hf:local:{qwen}", "--out", str(out), "--k", "2",
                                     "--setting", "original", "--cache", str(tmp_path / "cache"), "--device", "cpu",
                                     "-q", "--method", "ours:model=lite,face_size=32"])
        assert result.exit_code == 0, result.output
        records[root] = [{k: v for k, v in json.loads(line).items() if k != "seconds"}
                         for line in out.read_text().splitlines()]
    assert len(records["videos"]) == 2 and records["videos"][0]["frames"] == len(sampled.frames) == 3
    assert records["videos"] == records["folders"]
