"""Recordings as episodes: how fast their frames are sampled and extracted, against the tools' own command lines.

Video: a 3840x1920 H.264 360 video (made here: the sample panoramas panned, yuv420p, x264 `superfast` crf 23) is
sampled at 1 frame per second into lossless PNGs by `omnieqa.recordings.extract` (what `ingest`/`select` run on a
video), and by FFmpeg's own command line `ffmpeg -i IN -vf fps=1 OUT%05d.png` (Debian's `ffmpeg` package:
`apt-get install ffmpeg`; the section says so when it is missing), in the same run. Both decode every frame (H.264
must) and write one PNG per second of video; prints frames per second of each and the ratio (goal >= 1.0x).

Bag: a ROS 2 (mcap) bag of 1000 `sensor_msgs/CompressedImage` png images (1024x512, 10 Hz) is read into RGB
arrays by `omnieqa.recordings.rosbag.iter_bag_frames` at 10 fps (every image), and by rosbags' own reader loop
(`AnyReader.messages`, `deserialize`, OpenCV's `imdecode` and BGR->RGB) on the same messages; prints frames per
second of each and the ratio (goal >= 0.9x).

    python benchmarks/recordings.py [--seconds 24] [--images 1000] [--repeats 1]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from omnieqa.images import read_image
from omnieqa.recordings import RecordingOptions, extract

REPO = Path(__file__).resolve().parent.parent
PANORAMAS = sorted((REPO / "examples" / "sample_episode").glob("*.jpg"))


# --- video ----------------------------------------------------------------------------------------------------
def make_video(path: Path, seconds: float, rate: int = 30, size: tuple[int, int] = (3840, 1920)) -> Path:
    """An H.264 equirectangular video: each sample panorama in turn (5 s each), panning 1 degree per frame."""
    import av

    photos = [cv2.resize(read_image(p), size, interpolation=cv2.INTER_AREA) for p in PANORAMAS]
    step = size[0] // 360
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "h264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        stream.options = {"preset": "superfast", "crf": "23"}
        for i in range(round(seconds * rate)):
            image = np.roll(photos[(i // (5 * rate)) % len(photos)], step * i, axis=1)
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, rate)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def time_omnieqa(video: Path, work: Path) -> tuple[int, float, int]:
    """(frames, seconds, bytes written) of extracting the video at 1 fps into a fresh cache."""
    cache = work / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    start = time.perf_counter()
    extract(video, RecordingOptions(fps=1.0), cache)
    seconds = time.perf_counter() - start
    pngs = list(cache.rglob("*.png"))
    return len(pngs), seconds, sum(p.stat().st_size for p in pngs)


def time_ffmpeg(video: Path, work: Path) -> tuple[int, float, int]:
    """(frames, seconds, bytes written) of `ffmpeg -i IN -vf fps=1 OUT%05d.png`."""
    out = work / "ffmpeg"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    start = time.perf_counter()
    subprocess.run(["ffmpeg", "-v", "error", "-i", str(video), "-vf", "fps=1", str(out / "OUT%05d.png")],
                   check=True)
    seconds = time.perf_counter() - start
    pngs = list(out.glob("*.png"))
    return len(pngs), seconds, sum(p.stat().st_size for p in pngs)


def video_section(args, work: Path) -> None:
    print(f"video: making a {args.seconds:g} s 3840x1920 H.264 video ...", flush=True)
    video = make_video(work / "walk.mp4", args.seconds)
    print(f"  {video.stat().st_size / 1e6:.1f} MB")
    if shutil.which("ffmpeg") is None:
        print("  ffmpeg is not installed (Debian: apt-get install ffmpeg): only omnieqa is timed")
    rows = {"omnieqa": [], "ffmpeg": []}
    for _ in range(args.repeats):  # alternated, so a change in the machine's load falls on both
        rows["omnieqa"].append(time_omnieqa(video, work))
        if shutil.which("ffmpeg"):
            rows["ffmpeg"].append(time_ffmpeg(video, work))
    rates = {}
    for name, runs in rows.items():
        if runs:
            frames, seconds, size = min(runs, key=lambda r: r[1])
            rates[name] = frames / seconds
            print(f"  {name:8s} {frames} frames in {seconds:.2f} s: {rates[name]:.2f} frames/s "
                  f"({size / frames / 1e6:.1f} MB per PNG)")
    if len(rates) == 2:
        print(f"  ratio omnieqa / ffmpeg: {rates['omnieqa'] / rates['ffmpeg']:.2f}x (goal >= 1.0x)")


# --- bag ------------------------------------------------------------------------------------------------------
TOPIC = "/camera/image/compressed"


def make_bag(path: Path, images: int, size: tuple[int, int] = (1024, 512), rate_hz: int = 10) -> Path:
    """A ROS 2 mcap bag of `images` png CompressedImage messages: the sample panoramas panned, 10 Hz stamps."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    photos = [cv2.resize(read_image(p), size, interpolation=cv2.INTER_AREA)[..., ::-1] for p in PANORAMAS]
    start = 1_700_000_000 * 10**9
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection(TOPIC, "sensor_msgs/msg/CompressedImage", typestore=store)
        for i in range(images):
            stamp = start + i * 10**9 // rate_hz
            ok, png = cv2.imencode(".png", np.roll(photos[i % len(photos)], 7 * i, axis=1),
                                   [cv2.IMWRITE_PNG_COMPRESSION, 1])
            header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](
                sec=stamp // 10**9, nanosec=stamp % 10**9), frame_id="camera")
            message = types["sensor_msgs/msg/CompressedImage"](header=header, format="png", data=png.reshape(-1))
            writer.write(connection, stamp, store.serialize_cdr(message, message.__msgtype__))
    return path


def time_bag_omnieqa(bag: Path) -> tuple[int, float]:
    from omnieqa.recordings.rosbag import iter_bag_frames

    start = time.perf_counter()
    frames = sum(1 for _ in iter_bag_frames(bag, fps=10.0))
    return frames, time.perf_counter() - start


def time_bag_rosbags(bag: Path) -> tuple[int, float]:
    """rosbags' own reader loop, decoding each image with OpenCV into RGB."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    start = time.perf_counter()
    frames = 0
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        for connection, _, raw in reader.messages(connections=reader.connections):
            message = reader.deserialize(raw, connection.msgtype)
            image = cv2.cvtColor(cv2.imdecode(message.data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            frames += image.shape[0] > 0
    return frames, time.perf_counter() - start


def bag_section(args, work: Path) -> None:
    print(f"bag: writing {args.images} png images (1024x512) into an mcap bag ...", flush=True)
    bag = make_bag(work / "walk_bag", args.images)
    rows = {"omnieqa": [], "rosbags": []}
    for _ in range(args.repeats):
        rows["omnieqa"].append(time_bag_omnieqa(bag))
        rows["rosbags"].append(time_bag_rosbags(bag))
    rates = {}
    for name, runs in rows.items():
        frames, seconds = min(runs, key=lambda r: r[1])
        rates[name] = frames / seconds
        print(f"  {name:8s} {frames} frames in {seconds:.2f} s: {rates[name]:.1f} frames/s")
    print(f"  ratio omnieqa / rosbags: {rates['omnieqa'] / rates['rosbags']:.2f}x (goal >= 0.9x)")


# each section times one kind of recording in the same run as its peer
SECTIONS = [video_section, bag_section]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=24.0, help="length of the generated video")
    parser.add_argument("--images", type=int, default=1000, help="images in the generated bag")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs of each tool (the fastest is shown)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="omnieqa-bench-recordings-") as tmp:
        for section in SECTIONS:
            section(args, Path(tmp))


if __name__ == "__main__":
    main()
