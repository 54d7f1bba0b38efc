"""Writing real ROS bags with rosbags' own writers, for the tests of omnieqa.recordings.rosbag."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

KINDS = ("ros1", "sqlite3", "mcap", "bare-mcap")


class BagWriter:
    """A bag of one kind: "ros1" (.bag), "sqlite3" or "mcap" (ROS 2 folders), "bare-mcap" (the .mcap file alone,
    taken out of its folder when the writer closes). `path` is what a reader opens."""

    def __init__(self, folder: Path, kind: str, name: str = "walk"):
        self.kind = kind
        self.ros1 = kind == "ros1"
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:  # noetic's store lacks tf2_msgs; its definition is one line
            self.store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                   "tf2_msgs/msg/TFMessage"))
        if self.ros1:
            self.path = folder / f"{name}.bag"
            self.writer = Writer1(self.path)
        else:
            self.folder = folder / name
            plugin = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
            self.writer = Writer2(self.folder, version=9, storage_plugin=plugin)
            self.path = folder / f"{name}.mcap" if kind == "bare-mcap" else self.folder
        self.conns = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()
        if self.kind == "bare-mcap":
            (mcap,) = self.folder.glob("*.mcap")
            mcap.rename(self.path)
            shutil.rmtree(self.folder)

    def write(self, topic: str, stamp_ns: int, msg) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msg.__msgtype__, typestore=self.store)
        serialize = self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr
        self.writer.write(self.conns[topic], stamp_ns, serialize(msg, msg.__msgtype__))

    # -- messages --------------------------------------------------------------------------------------------
    def header(self, stamp_ns: int, frame_id: str):
        types = self.store.types
        stamp = types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if self.ros1:
            return types["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)
        return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def compressed(self, stamp_ns: int, rgb: np.ndarray, fmt: str = "png", frame_id: str = "camera"):
        ok, data = cv2.imencode("." + ("jpg" if fmt == "jpeg" else fmt), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return self.store.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(stamp_ns, frame_id), format=fmt, data=data.ravel())

    def raw(self, stamp_ns: int, pixels: np.ndarray, encoding: str, pad: int = 0, frame_id: str = "camera"):
        """A sensor_msgs/Image holding `pixels` (H, W, C) as they are, each row padded by `pad` bytes."""
        height, width = pixels.shape[:2]
        rows = pixels.reshape(height, -1)
        padded = np.concatenate([rows, np.full((height, pad), 7, np.uint8)], axis=1)
        return self.store.types["sensor_msgs/msg/Image"](
            header=self.header(stamp_ns, frame_id), height=height, width=width, encoding=encoding,
            is_bigendian=0, step=padded.shape[1], data=padded.ravel())

    def _transform(self, matrix: np.ndarray):
        types = self.store.types
        x, y, z, w = quaternion(matrix[:3, :3])
        return types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=matrix[0, 3], y=matrix[1, 3], z=matrix[2, 3]),
            rotation=types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))

    def tf(self, stamp_ns: int, edges: list[tuple[str, str, np.ndarray]]):
        """A tf2_msgs/TFMessage of (parent, child, 4x4 child-to-parent) transforms."""
        types = self.store.types
        return types["tf2_msgs/msg/TFMessage"](transforms=[
            types["geometry_msgs/msg/TransformStamped"](header=self.header(stamp_ns, parent), child_frame_id=child,
                                                        transform=self._transform(m)) for parent, child, m in edges])

    def _pose(self, matrix: np.ndarray):
        types = self.store.types
        t = self._transform(matrix)
        return types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=t.translation.x, y=t.translation.y, z=t.translation.z),
            orientation=t.rotation)

    def pose_stamped(self, stamp_ns: int, matrix: np.ndarray):
        return self.store.types["geometry_msgs/msg/PoseStamped"](header=self.header(stamp_ns, "map"),
                                                                pose=self._pose(matrix))

    def odometry(self, stamp_ns: int, matrix: np.ndarray, child: str = "camera"):
        """nav_msgs/Odometry: `matrix` is the child frame's pose in odom."""
        types = self.store.types
        pose = self._pose(matrix)
        zeros = np.zeros(36)
        vector = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return types["nav_msgs/msg/Odometry"](
            header=self.header(stamp_ns, "odom"), child_frame_id=child,
            pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=zeros),
            twist=types["geometry_msgs/msg/TwistWithCovariance"](
                twist=types["geometry_msgs/msg/Twist"](linear=vector, angular=vector), covariance=zeros))


def quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (3, 3), through its axis-angle vector (OpenCV's Rodrigues)."""
    rotvec = cv2.Rodrigues(np.asarray(rotation, np.float64))[0].ravel()
    angle = float(np.linalg.norm(rotvec))
    axis = rotvec / angle if angle > 0 else np.zeros(3)
    return (*(axis * np.sin(angle / 2)), float(np.cos(angle / 2)))


def rigid(yaw_deg: float = 0.0, translation=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 rigid transform: rotation by yaw_deg about `axis`, then `translation`."""
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.radians(yaw_deg) * np.asarray(axis, float))[0]
    m[:3, 3] = translation
    return m
