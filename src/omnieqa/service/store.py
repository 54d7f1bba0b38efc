"""The service's episodes on disk: streamed frames stored durably under the cache folder, or a folder opened by path.

Layout of one episode, `<cache>/service/episodes/<id>/`:

    episode.json    {"id": ..., "source": null for a streamed episode, else the folder it was opened from}
    000000.jpg ...  streamed frames, the uploaded bytes unchanged, named by index: the folder is itself a plain
                    episode folder, so `omnieqa select <that folder>` sees exactly the frames the service sees
    000000.json     a frame's optional pose (4x4 camera-to-world, metres) and timestamp (s)
    encoded.json    {"frames": n}: the frames the last published memory holds, where a restart resumes

A frame is acknowledged only once its file is on disk: written to a temporary name, fsynced, renamed into place
and the folder fsynced, so a kill -9 after the reply cannot lose it. An upload is checked completely (its pose and
timestamp, and its bytes decoded) before anything is renamed into place or an episode is created, so a refused
upload changes nothing: a file that is not an image, is truncated or has another size than the episode's frames,
a timestamp that is not finite. Temporary files are named after their writer (`store.write_temp`), and a
starting service removes those whose writer was killed (`remove_orphan_writes`).
"""

from __future__ import annotations

import json
import math
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ..episode import Episode, Frame, Pose, classify_frame, load_episode
from ..errors import ImageError, OmniEQAError
from ..memory import EpisodeMemory
from ..store import atomic_write, fsync_path, publish, remove_orphans, write_temp
from ..images import read_image

ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_FRAME_FILE = re.compile(r"^(\d{6})\.(jpg|png|webp)$")
_SUFFIX = {"JPEG": "jpg", "PNG": "png", "WEBP": "webp"}


class ServiceError(OmniEQAError):
    """A request the service refuses; `status` is the HTTP status it is answered with."""

    status = 400


class NotFound(ServiceError):
    status = 404


class Forbidden(ServiceError):
    status = 403


class Conflict(ServiceError):
    status = 409


class BadUpload(ServiceError):
    status = 422


def check_id(episode_id: str) -> str:
    """An episode id: 1-64 letters, digits, '_', '.', '-', starting with a letter or digit (so never '..')."""
    if not ID_PATTERN.fullmatch(episode_id) or ".." in episode_id:
        raise BadUpload(f"episode id {episode_id!r} is not allowed: use 1-64 letters, digits, '_', '.' or '-', "
                        "starting with a letter or digit, without '..'")
    return episode_id


def inside(path: str | Path, roots: list[Path]) -> Path:
    """`path` resolved (symlinks too; relative paths against the first root), if it lies inside one of `roots`."""
    candidate = Path(path)
    resolved = (candidate if candidate.is_absolute() else roots[0] / candidate).resolve()
    for root in roots:
        if resolved.is_relative_to(root.resolve()):
            return resolved
    allowed = ", ".join(str(r) for r in roots)
    raise Forbidden(f"path {str(path)!r} is outside the folders this server may read ({allowed}); "
                    "start it with --data FOLDER to allow another")


def parse_pose(text: str | None) -> Pose | None:
    """A pose from 16 numbers (row-major 4x4 camera-to-world; spaces, commas or a JSON list)."""
    if text is None or not text.strip():
        return None
    try:
        values = [float(v) for v in re.split(r"[\s,\[\]]+", text.strip()) if v]
    except ValueError:
        raise BadUpload("pose: expected 16 numbers (a row-major 4x4 camera-to-world matrix)") from None
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise BadUpload(f"pose: expected 16 finite numbers (a row-major 4x4 matrix), got {len(values)}")
    return Pose.from_matrix(np.array(values).reshape(4, 4))


def check_timestamp(timestamp: float | None) -> float | None:
    """A frame's timestamp in seconds (None: none); BadUpload for nan and infinities (a form's float takes them)."""
    if timestamp is not None and not math.isfinite(timestamp):
        raise BadUpload(f"timestamp must be a finite number of seconds, got {timestamp}")
    return timestamp


def _matrix(pose: Pose) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = pose.rotation, pose.position
    return matrix


@dataclass
class Upload:
    """An uploaded frame, decoded completely and written (fsynced) under a temporary name in the episodes folder."""

    path: Path
    size: tuple[int, int]  # (width, height)
    suffix: str

    @classmethod
    def stage(cls, folder: Path, data: bytes) -> "Upload":
        """Refuses (BadUpload, nothing left behind) bytes that are not a complete JPEG, PNG or WEBP image."""
        tmp = write_temp(folder, "upload", data)
        try:
            pixels = read_image(tmp)
            with Image.open(tmp) as im:
                suffix = _SUFFIX.get(im.format or "")
            if suffix is None:
                raise BadUpload("upload is not usable as a frame: only JPEG, PNG and WEBP files are stored")
            return cls(tmp, (pixels.shape[1], pixels.shape[0]), suffix)
        except ImageError as exc:
            tmp.unlink(missing_ok=True)
            raise BadUpload(f"upload is not usable as a frame: {exc.problem}") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


def remove_orphan_writes(episodes_dir: Path) -> list[Path]:
    """Remove what writers killed mid-write left (`store.remove_orphans`): uploads staged in the episodes folder
    (never acknowledged) and metadata files in each episode's folder. Returns what it removed."""
    folders = [episodes_dir, *(p for p in sorted(episodes_dir.iterdir()) if p.is_dir())]
    return [removed for folder in folders for removed in remove_orphans(folder)]


@dataclass
class Snapshot:
    """A published memory: the episode prefix it holds and what the page and replies say about it."""

    episode: Episode
    memory_bytes: int
    memory: "EpisodeMemory | None" = None  # the open memory of exactly these frames (None: no relevance model)


class EpisodeStore:
    """One episode of the service: its stored frames and its latest published snapshot (set by the encoder)."""

    def __init__(self, root: Path, source: Path | None = None, cache: Path | None = None):
        """`source`: the episode folder or recording it was opened from (None: a streamed episode); `cache`: where a
        recording's frames are extracted [default: the default cache]."""
        self.id, self.root, self.source = root.name, root, source
        self.lock = threading.Lock()  # one writer of frame indices at a time
        self.snapshot: Snapshot | None = None
        self.last_encoded = 0.0  # time.monotonic() of the encoder's last turn on this episode
        self.error: str | None = None
        self._size: tuple[int, int] | None = None
        if source is None:
            self.frames = self._stored_frames()
        else:
            self.frames = list(load_episode(source, cache_dir=cache).frames)
        self.resume_from = min(len(self.frames), self._read_encoded())

    @classmethod
    def create(cls, root: Path, source: Path | None = None, cache: Path | None = None) -> "EpisodeStore":
        if source is not None:
            load_episode(source, cache_dir=cache)  # what is no episode is refused before anything is written
        root.mkdir(parents=True, exist_ok=True)
        atomic_write(root / "episode.json", json.dumps({"id": root.name, "source": source and str(source)}).encode())
        fsync_path(root.parent)
        return cls(root, source, cache)

    @classmethod
    def open(cls, root: Path, cache: Path | None = None) -> "EpisodeStore":
        source = json.loads((root / "episode.json").read_text()).get("source")
        return cls(root, Path(source) if source else None, cache)

    def _stored_frames(self) -> list[Frame]:
        files = sorted((int(m.group(1)), p) for p in self.root.iterdir() if (m := _FRAME_FILE.match(p.name)))
        frames = []
        for index, path in files:
            if index != len(frames):  # cannot happen through the service: indices are allocated in order
                raise OmniEQAError(f"{self.root}: frame {len(frames):06d} is missing (found {path.name})")
            meta = path.with_suffix(".json")
            pose, timestamp = None, None
            if meta.exists():
                data = json.loads(meta.read_text())
                pose = Pose.from_matrix(np.array(data["pose"])) if data.get("pose") else None
                timestamp = data.get("timestamp")
            frames.append(Frame(index, path, pose, timestamp))
        return frames

    def _read_encoded(self) -> int:
        try:
            return int(json.loads((self.root / "encoded.json").read_text())["frames"])
        except (OSError, ValueError, KeyError, TypeError):
            return 0

    @property
    def size(self) -> tuple[int, int] | None:
        """(width, height) of the episode's frames; None before the first."""
        if self._size is None and self.frames:
            with Image.open(self.frames[0].path) as im:
                self._size = im.size
        return self._size

    def episode(self, n: int | None = None) -> Episode:
        """The first n stored frames (all by default) as an episode named by the id."""
        frames = tuple(self.frames[:n])
        size = self.size
        return Episode(name=self.id, root=self.source or self.root, frames=frames, kind=classify_frame(size),
                       size=size)

    def check_writable(self) -> None:
        if self.source is not None:
            raise Conflict(f"episode {self.id} was opened from the folder {self.source}; frames can be streamed "
                           "only into episodes created by uploading")

    def add(self, upload: "Upload", pose: Pose | None = None, timestamp: float | None = None) -> Frame:
        """Store a staged upload durably as the next frame and return it; refuses (BadUpload, nothing written)
        one of another size than the episode's frames."""
        self.check_writable()
        check_timestamp(timestamp)
        with self.lock:
            size = self.size
            if size is not None and upload.size != size:
                raise BadUpload(f"upload is {upload.size[0]}x{upload.size[1]} but the frames of episode {self.id} "
                                f"are {size[0]}x{size[1]}; all frames of an episode must share a size")
            index = len(self.frames)
            path = self.root / f"{index:06d}.{upload.suffix}"
            if pose is not None or timestamp is not None:
                meta = {"pose": None if pose is None else _matrix(pose).tolist(), "timestamp": timestamp}
                atomic_write(path.with_suffix(".json"), json.dumps(meta).encode())
            publish(upload.path, path)
            frame = Frame(index, path, pose, timestamp)
            self.frames.append(frame)
            return frame

    @property
    def encoded(self) -> int:
        """Frames in the published snapshot: every one of them encoded and searchable."""
        return len(self.snapshot.episode) if self.snapshot else 0

    def publish(self, snapshot: Snapshot) -> None:
        """Make a snapshot the one questions use, and record where a restart resumes."""
        atomic_write(self.root / "encoded.json", json.dumps({"frames": len(snapshot.episode)}).encode())
        self.error = None
        self.snapshot = snapshot

    def summary(self) -> dict:
        """What GET /episodes/{id} replies."""
        stored, encoded = len(self.frames), self.encoded
        size = self.size
        return {"id": self.id, "source": self.source and str(self.source), "frames_stored": stored,
                "frames_encoded": encoded, "pending": stored - encoded,
                "frame_size": list(size) if size else None,
                "kind": classify_frame(size) if size else None,
                "memory_bytes": self.snapshot.memory_bytes if self.snapshot else 0, "error": self.error}
