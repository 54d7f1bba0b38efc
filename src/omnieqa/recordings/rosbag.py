"""ROS bags as episodes, read with the pure-Python `rosbags` library (no ROS installation).

A bag is a ROS 1 `.bag` file, a ROS 2 bag folder (holding `metadata.yaml`, with sqlite3 `.db3` or `.mcap`
storage) or a bare `.mcap` file. One image topic (`sensor_msgs/CompressedImage` in jpeg or png, or
`sensor_msgs/Image` in rgb8, bgr8, rgba8, bgra8 or mono8) gives the frames, sampled by header stamp: at
t = t0, t0 + 1/fps, ... (t0 the first image's stamp) the frame on screen is the last with stamp <= t (the last
image stays on screen for as long as the gap before it, its frame period).

Poses come from `/tf` and `/tf_static` (the transform from the world frame to the image's `header.frame_id`,
composed through the tree and interpolated at the image stamp: slerp of rotations and lerp of translations
between the neighbouring transforms of every moving edge), or from a `nav_msgs/Odometry` or
`geometry_msgs/PoseStamped` topic (interpolated the same way; an Odometry pose is carried from its child frame
to the image's through the tf tree where that connects them, else taken as the camera's). ROS poses
follow REP-103 (camera x forward = the panorama's centre column, y left, z up; the world z up); they are turned
into the episode convention (habitat's y-up world, camera looking down -z) by T -> W T W^T (see
`ros_poses.ROS_TO_HABITAT`).

Images stream: the reader holds one undecoded message ahead, so memory does not grow with the bag; the poses
(a few floats per transform) are read in a first pass over the pose topics only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..errors import EpisodeError, MissingPackageError, ParameterError
from .ros_poses import PoseTrack, TfTree, Track, to_episode

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
TF_TOPICS = ("/tf", "/tf_static")
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_COMPRESSED_FORMATS = ("jpeg", "jpg", "png")

@dataclass(frozen=True, eq=False)
class BagFrame:
    """One sampled image: its header stamp in seconds (and exact nanoseconds), the image (H, W, 3) uint8 RGB,
    and its (4, 4) float64 camera-to-world pose in the episode convention, or None."""

    timestamp: float
    image: np.ndarray
    pose: np.ndarray | None
    stamp_ns: int = 0


def is_bag(path: Path) -> bool:
    """True for a ROS 1 `.bag` file, a ROS 2 bag folder (holding `metadata.yaml`) or an `.mcap` file."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.is_file() and path.suffix.lower() in (".bag", ".mcap")


def describe_bag(path: Path) -> dict:
    """What a bag holds: {"kind": "ros1"|"ros2", "topics": [{"name", "type", "count", "rate_hz"}],
    "duration_s", "start_s"}. rate_hz is the topic's mean rate over the bag's span (None for a single message)."""
    path = Path(path)
    with _open(path) as reader:
        duration = reader.duration / 1e9 if reader.message_count else 0.0
        topics = [{"name": name, "type": info.msgtype, "count": info.msgcount,
                   "rate_hz": (info.msgcount - 1) / duration if duration > 0 and info.msgcount > 1 else None}
                  for name, info in sorted(reader.topics.items())]
        start = reader.start_time / 1e9 if reader.message_count else None
        return {"kind": "ros2" if reader.is2 else "ros1", "topics": topics, "duration_s": duration,
                "start_s": start}


def iter_bag_frames(path: Path, fps: float, topic: str | None = None, world_frame: str | None = None,
                    pose_topic: str | None = None,
                    report: Callable[[str], None] | None = None) -> Iterator[BagFrame]:
    """The frames of a bag's image topic sampled at `fps` (Hz) by header stamp, with their poses.

    world_frame: the tf frame poses are given in (None: `map`, else `odom` when the tree has no `map`).
    pose_topic: read poses from this Odometry or PoseStamped topic instead of tf.
    report: told once, at the end, how many frames got no pose (a stamp outside the pose data).
    Raises ParameterError for an fps that is not a positive number, EpisodeError (one line) for an unknown, missing, ambiguous or empty image topic, an unsupported
    encoding, a tf tree that does not connect the world frame and the image's frame, and a truncated or corrupt
    bag or message; in the last cases the frames before the damage are yielded first.
    """
    path = Path(path)
    if not (fps > 0 and math.isfinite(fps)):
        raise ParameterError(f"--fps {fps}: must be a positive number of frames per second")
    with _open(path) as reader:
        image_conns = _image_connections(path, reader, topic)
        poses = _pose_source(path, reader, world_frame, pose_topic)
        taken = missing = 0
        for stamp_ns, frame_id, msg, index in _sampled(path, reader, image_conns, fps):
            image = _decode(path, msg, index)
            pose = poses.at(frame_id, stamp_ns) if poses is not None else None
            taken += 1
            missing += pose is None
            yield BagFrame(stamp_ns / 1e9, image, None if pose is None else to_episode(pose), stamp_ns)
        if missing and report is not None:
            why = "no tf or pose topic" if poses is None else "their stamps lie outside the pose data"
            report(f"{path}: {missing} of {taken} frames have no pose ({why})")


# -- opening and choosing topics ---------------------------------------------------------------------------

def _open(path: Path):
    """A context manager giving the bag's reader; EpisodeError when it is no bag or cannot be opened."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise MissingPackageError.from_import_error(exc, "reading ROS bags") or exc
    if not path.exists():
        raise EpisodeError(path, "bag not found")
    if not is_bag(path):
        raise EpisodeError(path, "is not a ROS bag (a .bag file, a ROS 2 folder with metadata.yaml, or .mcap)")
    # bags from ROS 2 before Iron carry no message definitions: the standard ones come from this store
    return _GuardedReader(path, lambda: AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)))


class _GuardedReader:
    """Context manager around AnyReader. A bag whose index does not read (a ROS 1 bag or MCAP file cut short)
    is read front to back up to the damage instead (salvage.SalvageReader); other open errors become one-line
    EpisodeErrors naming the bag."""

    def __init__(self, path: Path, make_reader: Callable[[], object]):
        self.path, self.make_reader, self.reader, self.entered = path, make_reader, None, None

    def __enter__(self):
        from .salvage import SalvageReader

        try:  # AnyReader reads a ROS 2 folder's metadata.yaml when it is made, the storage when it is entered
            self.reader = self.make_reader()
            self.entered = self.reader.__enter__()
        except Exception as exc:  # rosbags raises many kinds (ReaderError, struct.error, sqlite3, KeyError)
            try:
                self.entered = SalvageReader(self.path)
            except Exception:  # salvage.Damaged: not even its start reads; or its type definitions do not parse
                raise EpisodeError(self.path, f"cannot be opened: truncated or corrupt ({_one_line(exc)})") \
                    from None
            return self.entered
        self.entered = self.reader
        return self.reader

    def __exit__(self, *exc_info):
        if self.entered is not self.reader:
            return False
        try:
            return self.reader.__exit__(*exc_info)
        except Exception:  # closing a damaged bag must not hide the error that is propagating
            if exc_info[0] is None:
                raise
            return False


def _image_connections(path: Path, reader, topic: str | None) -> list:
    """The connections of the chosen image topic; EpisodeError naming the image topics when none fits."""
    images = sorted({c.topic for c in reader.connections if c.msgtype in IMAGE_TYPES})
    listed = ", ".join(images) or "none"
    if topic is None:
        if not images:
            raise EpisodeError(path, "has no image topic (sensor_msgs/Image or sensor_msgs/CompressedImage)")
        if len(images) > 1:
            raise EpisodeError(path, f"has several image topics ({listed}); pick one with --topic")
        topic = images[0]
    elif topic not in images:
        raise EpisodeError(path, f"has no image topic {topic!r} (image topics: {listed})")
    conns = [c for c in reader.connections if c.topic == topic]
    if sum(c.msgcount for c in conns) == 0:
        raise EpisodeError(path, f"image topic {topic} has no messages")
    return conns


# -- sampling by stamp ---------------------------------------------------------------------------------------

def _sampled(path: Path, reader, conns: list, fps: float) -> Iterator[tuple[int, str, object, int]]:
    """(stamp ns, frame_id, message, index) of the messages on screen at t0 + i/fps, each once, in time order.

    A message is on screen at grid time t when its stamp <= t < the next message's stamp (the last one for as
    long as the gap before it, its frame period); holding one message back decides that without reading ahead
    further. Messages whose stamp goes backwards are skipped. At damaged data the messages before it are
    yielded, then the error is raised.
    """
    period = 1e9 / fps
    t0 = None
    held = None  # (stamp, frame_id, msg, index) of the last message, not yet known to be taken
    gap = 1  # ns the last message stays on screen after the bag ends: the gap before it
    try:
        for index, msg in _messages(path, reader, conns):
            stamp = _stamp_ns(msg.header.stamp)
            if t0 is None:
                t0 = stamp
            if held is not None:
                if stamp < held[0]:
                    continue
                if _grid_point_in(held[0], stamp, t0, period):
                    yield held
                gap = max(1, stamp - held[0])
            held = (stamp, msg.header.frame_id, msg, index)
    except EpisodeError:
        if held is not None and _grid_point_in(held[0], held[0] + gap, t0, period):
            yield held  # the last intact message, as at the end of a bag
        raise
    if held is None:
        raise EpisodeError(path, f"image topic {conns[0].topic} has no messages")
    if _grid_point_in(held[0], held[0] + gap, t0, period):
        yield held


def _grid_point_in(start: int, stop: int, t0: int, period: float) -> bool:
    """Whether a grid time t0 + round(i * period) lies in [start, stop) (ns)."""
    i = max(0, math.ceil((start - t0) / period) - 1)
    while t0 + round(i * period) < start:
        i += 1
    return t0 + round(i * period) < stop


def _messages(path: Path, reader, conns: list, stop_at_damage: bool = False) -> Iterator[tuple[int, object]]:
    """(index, deserialized message) of the connections' messages in log order; EpisodeError saying where the
    bag stopped when its data or a message is damaged (or, with stop_at_damage, a quiet end at damaged data:
    the poses before it still serve the images before it, whose pass reports the damage)."""
    raw = reader.messages(connections=conns)
    index, last_ns = 0, None
    while True:
        try:
            conn, log_ns, data = next(raw)
        except StopIteration:
            return
        except Exception as exc:  # a damaged chunk or page: rosbags raises its own, struct, zlib or sqlite errors
            if stop_at_damage:
                return
            where = "before the first message" if last_ns is None else \
                f"after {index} messages on {conns[0].topic} (at log time {last_ns / 1e9:.3f} s)"
            raise EpisodeError(path, f"is truncated or corrupt: reading stopped {where} ({_one_line(exc)})") \
                from None
        try:
            msg = reader.deserialize(data, conn.msgtype)
        except Exception as exc:
            raise EpisodeError(path, f"message {index} on {conn.topic} (log time {log_ns / 1e9:.3f} s) is "
                                     f"corrupt ({_one_line(exc)})") from None
        yield index, msg
        index, last_ns = index + 1, log_ns


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# -- decoding images -----------------------------------------------------------------------------------------

def _decode(path: Path, msg, index: int) -> np.ndarray:
    """The message's image as (H, W, 3) uint8 RGB; EpisodeError for an unsupported encoding or a damaged one."""
    import cv2

    if hasattr(msg, "format"):  # CompressedImage: "jpeg", "png", or image_transport's "bgr8; jpeg compressed bgr8"
        fmt = msg.format.lower()
        if not any(name in fmt for name in _COMPRESSED_FORMATS):
            raise EpisodeError(path, f"compressed image format {msg.format!r} is not supported (jpeg, png)")
        rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.11 decodes straight to RGB
        image = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag)
        if image is None:
            raise EpisodeError(path, f"image message {index} ({msg.format}) does not decode")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if rgb_flag is None else image
    encoding = msg.encoding.lower()
    channels = _CHANNELS.get(encoding)
    if channels is None:
        raise EpisodeError(path, f"image encoding {msg.encoding!r} is not supported "
                                 f"({', '.join(_CHANNELS)})")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < width * channels or data.size < height * step:
        raise EpisodeError(path, f"image message {index} holds {data.size} bytes; a {width}x{height} {encoding} "
                                 f"image with step {step} needs {height * step}")
    # rows may be padded to `step` bytes: cut every row to its pixels
    pixels = data[:height * step].reshape(height, step)[:, :width * channels].reshape(height, width, channels)
    if encoding == "rgb8":
        return np.ascontiguousarray(pixels)
    conversion = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
                  "mono8": cv2.COLOR_GRAY2RGB}[encoding]
    return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)


# -- poses: read from the bag here, composed and interpolated in ros_poses ---------------------------------

def _pose_source(path: Path, reader, world_frame: str | None, pose_topic: str | None):
    """A TfTree, a PoseTrack, or None when the bag has no tf and no pose topic was asked for."""
    tree = _tf_tree(path, reader, world_frame)
    if pose_topic is None:
        return tree
    conns = [c for c in reader.connections if c.topic == pose_topic]
    if not conns or conns[0].msgtype not in POSE_TYPES:
        found = [c.topic for c in reader.connections if c.msgtype in POSE_TYPES]
        raise EpisodeError(path, f"has no pose topic {pose_topic!r} (Odometry or PoseStamped topics: "
                                 f"{', '.join(sorted(set(found))) or 'none'})")
    track, child = Track(), None
    for _, msg in _messages(path, reader, conns, stop_at_damage=True):
        odometry = hasattr(msg, "child_frame_id")
        pose = msg.pose.pose if odometry else msg.pose
        child = msg.child_frame_id.lstrip("/") if odometry else None
        track.add(_stamp_ns(msg.header.stamp), _xyz(pose.position), _xyzw(pose.orientation), False)
    if not track.stamps:
        raise EpisodeError(path, f"pose topic {pose_topic} has no messages")
    track.freeze()
    return PoseTrack(track, child, tree)


def _tf_tree(path: Path, reader, world_frame: str | None) -> TfTree | None:
    """The bag's tf tree from /tf_static and /tf, or None when it has neither."""
    edges: dict[str, tuple[str, Track]] = {}
    for name in TF_TOPICS[::-1]:  # /tf_static first: a static edge then ignores stray dynamic copies
        conns = [c for c in reader.connections if c.topic == name and c.msgtype == "tf2_msgs/msg/TFMessage"]
        if not conns:
            continue
        for _, msg in _messages(path, reader, conns, stop_at_damage=True):
            for transform in msg.transforms:
                child, parent = transform.child_frame_id.lstrip("/"), transform.header.frame_id.lstrip("/")
                track = edges.setdefault(child, (parent, Track()))[1]
                edges[child] = (parent, track)
                track.add(_stamp_ns(transform.header.stamp), _xyz(transform.transform.translation),
                          _xyzw(transform.transform.rotation), name == "/tf_static")
    if not edges:
        return None
    for _, track in edges.values():
        track.freeze()
    return TfTree(path, edges, world_frame)


def _xyz(v) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _xyzw(q) -> tuple[float, float, float, float]:
    return (float(q.x), float(q.y), float(q.z), float(q.w))


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
