"""Recordings as episodes: an equirectangular video file (`video.py`) or a ROS bag (`rosbag.py`).

A recording becomes an Episode by extracting its sampled frames once into a content-addressed folder under the
cache:

    <cache>/recordings/<content hash of the recording, 16 hex>/<picture key>/<timestamp in ns>.png
    <cache>/recordings/<content hash>/frames-<options key>.json

One lossless PNG per sampled frame, named by its timestamp, written atomically (a killed extraction resumes: the
frames already there are kept, its temporary files swept); the index `frames-*.json` ([{"file", "timestamp" (s),
"pose" (16 numbers, row-major camera-to-world in the episode convention, or null)}]) is written last, once every
frame is there, and a later load reads only it. The picture key names what decides the pixels (the stereo eye; the
bag's image topic), the options key everything that decides the frame list (the fps grid, poses' sources), so a
denser `--fps` grid reuses the frames it shares (same timestamp, same file) and the memory, which knows a frame by
its file's content, encodes nothing twice.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..checks import check_choice
from ..episode_types import Episode, Frame, Pose, classify_frame
from ..errors import EpisodeError, ParameterError
from ..images import image_size
from ..store import HashLedger, atomic_write, default_cache_dir, remove_orphans
from .video import VIDEO_SUFFIXES

RecordingKind = Literal["video", "bag"]
RECORDING_SUFFIXES = (*VIDEO_SUFFIXES, ".bag", ".mcap")  # of a recording file (a ROS 2 bag may be a folder)
_FORMAT = 1  # of the frames index; a change re-extracts
_PENDING = 4  # frames waiting for their PNG to be written


@dataclass(frozen=True)
class RecordingOptions:
    """How a recording becomes an episode: frames per second of recording time; which eye of a stereo video;
    a bag's image topic (None: its only one), world frame (None: map, else odom) and pose topic (None: /tf)."""

    fps: float = 1.0
    stereo: Literal["mono", "top-bottom"] = "mono"
    topic: str | None = None
    world_frame: str | None = None
    pose_topic: str | None = None

    def __post_init__(self):
        if not (isinstance(self.fps, (int, float)) and np.isfinite(self.fps) and self.fps > 0):
            raise ParameterError(f"--fps must be a positive number of frames per second, got {self.fps}")
        check_choice(self.stereo, ("mono", "top-bottom"), "--stereo")


@dataclass(frozen=True, eq=False)
class SampledFrame:
    """A frame of a recording: time (s; exact in ns), uint8 (H, W, 3) RGB pixels, pose (4, 4) or None."""

    timestamp: float
    ns: int
    image: np.ndarray
    pose: np.ndarray | None = None


def recording_kind(path: str | Path) -> RecordingKind | None:
    """'video' for a video file (by suffix: .mp4 .mov .m4v .mkv .webm .avi), 'bag' for a ROS 1 `.bag`, an `.mcap`
    file or a ROS 2 bag folder (holding `metadata.yaml`), else None (an episode folder)."""
    from .rosbag import is_bag

    path = Path(path)
    if is_bag(path):
        return "bag"
    return "video" if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES else None


def is_recording(path: str | Path) -> bool:
    return recording_kind(path) is not None


def _content_files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]


def content_key(path: Path, cache_dir: Path) -> str:
    """16 hex digits of a hash of the recording's bytes (every file of a bag folder), re-read only when the
    cache's hash ledger cannot vouch for the files (`omnieqa.store.hashes`)."""
    files = _content_files(path)
    hashes = HashLedger(cache_dir).hashes(files)
    names = [str(f.relative_to(path)) if path.is_dir() else "" for f in files]
    return hashlib.sha256(json.dumps([names, hashes]).encode()).hexdigest()[:16]


def _keys(kind: RecordingKind, options: RecordingOptions) -> tuple[str, str]:
    """(picture key, options key) of the module docstring."""
    picture = options.stereo if kind == "video" else "topic-" + hashlib.sha256(
        str(options.topic).encode()).hexdigest()[:8]
    fields = json.dumps([_FORMAT, kind, asdict(options)], sort_keys=True)
    return picture, hashlib.sha256(fields.encode()).hexdigest()[:12]


def iter_frames(path: Path, kind: RecordingKind, options: RecordingOptions,
                report=None) -> Iterator[SampledFrame]:
    """The sampled frames of a recording, streamed in time order (errors: EpisodeError, after the frames before
    the damage). `report`: called with one-line notes (a bag's frames without a pose)."""
    if kind == "video":
        from .video import iter_video_frames

        for frame in iter_video_frames(path, options.fps, options.stereo):
            yield SampledFrame(frame.timestamp, frame.ns, frame.image)
        return
    from .rosbag import iter_bag_frames

    for frame in iter_bag_frames(path, options.fps, options.topic, options.world_frame, options.pose_topic,
                                 report=report):
        yield SampledFrame(frame.timestamp, frame.stamp_ns, frame.image, frame.pose)


def _pose_list(pose: np.ndarray | None) -> list[float] | None:
    """A (4, 4) pose as 16 numbers, row-major; None stays None."""
    return None if pose is None else [float(v) for v in np.asarray(pose, np.float64).reshape(16)]


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    # compression 1: lossless like any level, several times faster to write than OpenCV's default 3
    ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise OSError(f"PNG encoding of {path.name} failed")
    atomic_write(path, data.tobytes())


def extract(path: Path, options: RecordingOptions, cache_dir: Path, report=None) -> Path:
    """Extract the recording's sampled frames under `cache_dir` (module docstring), unless done before; returns
    the frames index. An error midway leaves the frames written so far (a retry reuses them) and no index."""
    kind = recording_kind(path)
    # the first frame before anything is written: a recording that cannot be read (its size, its projection,
    # its topic) leaves the cache as it was
    frames = iter_frames(path, kind, options, report)
    first = next(frames, None)
    if first is None:
        raise EpisodeError(path, "holds no frame to sample")
    root = Path(cache_dir) / "recordings" / content_key(path, Path(cache_dir))
    picture, key = _keys(kind, options)
    index = root / f"frames-{key}.json"
    if index.is_file():
        frames.close()
        return index
    folder = root / picture
    folder.mkdir(parents=True, exist_ok=True)
    remove_orphans(folder)
    entries = []
    # PNGs are compressed in threads (OpenCV releases the GIL) while the decoder runs ahead; at most
    # _PENDING frames wait, so memory stays bounded
    with ThreadPoolExecutor(_PENDING) as pool:
        pending: deque = deque()
        for frame in itertools.chain([first], frames):
            png = folder / f"{frame.ns}.png"
            if not png.is_file():
                pending.append(pool.submit(_write_png, png, frame.image))
            while len(pending) >= _PENDING or (pending and pending[0].done()):
                pending.popleft().result()
            entries.append({"file": f"{picture}/{png.name}", "timestamp": frame.timestamp,
                            "pose": _pose_list(frame.pose)})
        for job in pending:
            job.result()
    atomic_write(index, json.dumps({"format": _FORMAT, "source": str(path), "options": asdict(options),
                                    "frames": entries}, indent=1).encode())
    return index


def load_recording(path: str | Path, options: RecordingOptions | None = None,
                   cache_dir: str | Path | None = None, report=None) -> Episode:
    """The recording as an Episode of its sampled frames (extracted on first use), each with its timestamp (s)
    and pose; named by the recording's file name, rooted at the recording."""
    path = Path(path)
    if recording_kind(path) is None:
        raise EpisodeError(path, "is no recording (a video file, a ROS 1 .bag, an .mcap file or a ROS 2 bag "
                                 "folder)")
    index = extract(path, options or RecordingOptions(), Path(cache_dir or default_cache_dir()), report)
    listing = json.loads(index.read_text())["frames"]
    frames = tuple(Frame(index=i, path=index.parent / entry["file"], timestamp=entry["timestamp"],
                         pose=Pose.from_matrix(np.reshape(entry["pose"], (4, 4))) if entry["pose"] else None)
                   for i, entry in enumerate(listing))
    size = image_size(frames[0].path)  # (width, height), from the PNG's header
    return Episode(name=path.stem if path.is_file() else path.name, root=path, frames=frames,
                   kind=classify_frame(size), size=size)


def describe_recording(path: str | Path, options: RecordingOptions | None = None, report=None) -> dict:
    """What `omnieqa inspect` prints: what the recording holds (a video's streams, size, duration and fps; a
    bag's topics with types, counts and rates) and the frames an episode would take at these options, each
    with its timestamp (s) and pose (16 numbers, row-major camera-to-world in the episode convention, or null).
    Decodes the recording but writes nothing."""
    path = Path(path)
    options = options or RecordingOptions()
    kind = recording_kind(path)
    if kind is None:
        raise EpisodeError(path, "is no recording (a video file, a ROS 1 .bag, an .mcap file or a ROS 2 bag "
                                 "folder)")
    if kind == "video":
        from .video import describe_video

        summary = describe_video(path)
    else:
        from .rosbag import describe_bag

        summary = describe_bag(path)
    frames = []
    size = None
    for frame in iter_frames(path, kind, options, report):
        size = size or [int(frame.image.shape[1]), int(frame.image.shape[0])]
        frames.append({"index": len(frames), "timestamp": frame.timestamp, "pose": _pose_list(frame.pose)})
    return {"path": str(path), **summary, "options": asdict(options), "frame_size": size, "frames": frames}
