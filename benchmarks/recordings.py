"""Recordings as episodes: how fast their frames are sampled and extracted, against the tools' own command lines.

Video: a 3840x1920 H.264 360 video (made here: the sample panoramas panned, yuv420p, x264 `superfast` crf 23) is
sampled at 1 frame per second into lossless PNGs by `omnieqa.recordings.extract` (what `ingest`/`select` run on a
video), and by FFmpeg's own command line `ffmpeg -i IN -vf fps=1 OUT%05d.png` (Debian's `ffmpeg` package:
`apt-get install ffmpeg`; the section says so when it is missing), in the same run. Both decode every frame (H.264
must) and write one PNG per second of video; prints frames per second of each and the ratio (goal >= 1.0x).

    python benchmarks/recordings.py [--seconds 24] [--repeats 1]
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


# each section times one kind of recording in the same run as its peer
SECTIONS = [video_section]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=24.0, help="length of the generated video")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs of each tool (the fastest is shown)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="omnieqa-bench-recordings-") as tmp:
        for section in SECTIONS:
            section(args, Path(tmp))


if __name__ == "__main__":
    main()
