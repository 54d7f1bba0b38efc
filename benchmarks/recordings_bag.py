"""Reading a ROS bag: `iter_bag_frames` against rosbags' own reader loop on the same messages, same process.

Writes a bag (ROS 2 mcap by default) of N png CompressedImage messages (512x256 crops of a real photo, 30 Hz
stamps), then times, alternating and best of --repeats:
- omnieqa: `iter_bag_frames(bag, fps=1000)`, a grid denser than the stamps, so every frame is taken (decoded to
  RGB, stamp and pose lookup included);
- rosbags: `AnyReader.messages` + `deserialize` + `cv2.imdecode` of every message (BGR, no conversion).
Prints frames per second of each and their ratio (goal >= 0.9x).

    python benchmarks/recordings_bag.py [--frames 1000] [--kind mcap|sqlite3|ros1] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from omnieqa.recordings.rosbag import iter_bag_frames

PHOTO = Path(__file__).resolve().parent.parent / "examples" / "sample_episode" / "01_bedroom.jpg"
SIZE = (512, 256)


def write_bag(folder: Path, kind: str, n: int) -> Path:
    """A bag of n png frames: 512x256 windows sliding across the photo, stamps 1/30 s apart."""
    photo = cv2.resize(cv2.imread(str(PHOTO)), (2 * SIZE[0], SIZE[1]))
    ros1 = kind == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    path = folder / ("bench.bag" if ros1 else "bench")
    writer = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=StoragePlugin[kind.upper()])
    types = store.types
    with writer:
        conn = writer.add_connection("/camera/image/compressed", "sensor_msgs/msg/CompressedImage", typestore=store)
        serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
        for i in range(n):
            stamp_ns = 1_700_000_000 * 10**9 + i * 10**9 // 30
            x = (i * 7) % SIZE[0]
            _, png = cv2.imencode(".png", photo[:, x:x + SIZE[0]], [cv2.IMWRITE_PNG_COMPRESSION, 1])
            stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
            header = (types["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="camera") if ros1 else
                      types["std_msgs/msg/Header"](stamp=stamp, frame_id="camera"))
            msg = types["sensor_msgs/msg/CompressedImage"](header=header, format="png", data=png.ravel())
            writer.write(conn, stamp_ns, serialize(msg, msg.__msgtype__))
    return path


def read_omnieqa(path: Path) -> int:
    return sum(1 for _ in iter_bag_frames(path, 1000.0, None, None, None))


def read_rosbags(path: Path) -> int:
    count = 0
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == "/camera/image/compressed"]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            image = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
            count += image is not None
    return count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--kind", choices=("mcap", "sqlite3", "ros1"), default="mcap")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = write_bag(Path(tmp), args.kind, args.frames)
        best = {"omnieqa": float("inf"), "rosbags": float("inf")}
        for _ in range(args.repeats):  # alternating, so load on the machine hits both alike
            for name, read in (("omnieqa", read_omnieqa), ("rosbags", read_rosbags)):
                start = time.perf_counter()
                assert read(path) == args.frames
                best[name] = min(best[name], time.perf_counter() - start)
    fps = {name: args.frames / seconds for name, seconds in best.items()}
    print(f"{args.frames} png frames {SIZE[0]}x{SIZE[1]} in a {args.kind} bag, best of {args.repeats}:")
    print(f"  omnieqa iter_bag_frames            {fps['omnieqa']:8.1f} frames/s")
    print(f"  rosbags AnyReader + cv2.imdecode   {fps['rosbags']:8.1f} frames/s")
    print(f"  ratio {fps['omnieqa'] / fps['rosbags']:.2f}x (goal >= 0.9x)")


if __name__ == "__main__":
    main()
