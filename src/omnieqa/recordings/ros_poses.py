"""Poses of a ROS bag as the episode needs them: the tf tree composed frame to frame and interpolated at an image's
stamp (slerp of rotations and lerp of translations between the neighbouring transforms of every moving edge), a
pose topic's track carried to the camera through it, and REP-103 axes turned into the episode convention. Plain
NumPy over transforms that `rosbag.py` reads from the bag; no `rosbags` here.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from pathlib import Path

import numpy as np

from ..errors import EpisodeError

# A ROS vector (x forward, y left, z up) in habitat's axes (x right, y up, z backward): (-y, z, -x). The same W
# maps the REP-103 camera frame to the episode's camera frame (looking down -z) and the z-up world to the y-up
# one, so a ROS camera-to-world T becomes W T W^T. det W = +1: a proper rotation, no mirroring.
ROS_TO_HABITAT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


class Track:
    """Timed rigid transforms of one edge (parent -> child): stamps (ns), translations (N, 3), unit quaternions
    (N, 4) as x, y, z, w; or one static transform."""

    def __init__(self):
        self.stamps: list[int] = []
        self.translations: list[tuple[float, float, float]] = []
        self.rotations: list[tuple[float, float, float, float]] = []
        self.static = False

    def add(self, stamp: int, translation, rotation, static: bool):
        if static:  # a latched transform holds at every time; the last one published wins
            self.stamps, self.translations, self.rotations = [stamp], [translation], [rotation]
            self.static = True
        elif not self.static:
            self.stamps.append(stamp)
            self.translations.append(translation)
            self.rotations.append(rotation)

    def freeze(self):
        order = np.argsort(self.stamps, kind="stable")
        self.stamps = [self.stamps[i] for i in order]
        self.t = np.asarray(self.translations, dtype=np.float64)[order]
        q = np.asarray(self.rotations, dtype=np.float64)[order]
        self.q = q / np.linalg.norm(q, axis=1, keepdims=True)

    def at(self, stamp: int) -> np.ndarray | None:
        """The (4, 4) transform at `stamp` (ns), interpolated; None outside the track's stamps."""
        if self.static:
            return matrix(self.t[0], self.q[0])
        i = bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return matrix(self.t[i], self.q[i])
        if i == 0 or i == len(self.stamps):
            return None
        s0, s1 = self.stamps[i - 1], self.stamps[i]
        a = (stamp - s0) / (s1 - s0)
        return matrix((1 - a) * self.t[i - 1] + a * self.t[i], slerp(self.q[i - 1], self.q[i], a))


class TfTree:
    """The tf tree of a bag: child frame -> (parent frame, track)."""

    def __init__(self, path: Path, edges: dict[str, tuple[str, Track]], world_frame: str | None):
        self.path, self.edges = path, edges
        frames = set(edges) | {parent for parent, _ in edges.values()}
        if world_frame is None:
            world_frame = "map" if "map" in frames else "odom"
        self.world, self.frames = world_frame, frames
        self.chains: dict[tuple[str, str], tuple[list[Track], list[Track]] | None] = {}

    def _ancestors(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.edges and len(chain) <= len(self.edges):
            chain.append(self.edges[chain[-1]][0])
        return chain

    def _chain(self, target: str, source: str) -> tuple[list[Track], list[Track]] | None:
        """The tracks from the common ancestor down to `target` and down to `source`; None when the tree does
        not connect them."""
        if (target, source) not in self.chains:
            up_target, up_source = self._ancestors(target), self._ancestors(source)
            common = next((f for f in up_source if f in up_target), None)
            self.chains[target, source] = None if common is None else \
                (self._tracks(up_target, common), self._tracks(up_source, common))
        return self.chains[target, source]

    def _tracks(self, chain: list[str], ancestor: str) -> list[Track]:
        """The tracks from `ancestor` down a chain of frames (listed child first)."""
        return [self.edges[f][1] for f in chain[:chain.index(ancestor)]][::-1]

    def connects(self, target: str, source: str) -> bool:
        return self._chain(target, source) is not None

    def transform(self, target: str, source: str, stamp: int) -> np.ndarray | None:
        """The (4, 4) source-to-target transform (ROS axes) at `stamp`, or None outside the tf data."""
        chain = self._chain(target, source)
        if chain is None:
            known = "" if source in self.frames and target in self.frames else \
                f"; frames in the tree: {', '.join(sorted(self.frames))}"
            raise EpisodeError(self.path, f"the tf tree does not connect {target!r} and the image frame "
                                          f"{source!r}{known}")
        down_target, down_source = (compose(tracks, stamp) for tracks in chain)
        if down_target is None or down_source is None:
            return None
        return np.linalg.inv(down_target) @ down_source

    def at(self, frame: str, stamp: int) -> np.ndarray | None:
        """The (4, 4) frame-to-world transform (ROS axes) at `stamp`, or None outside the tf data."""
        return self.transform(self.world, frame, stamp)


class PoseTrack:
    """Poses of an Odometry or PoseStamped topic. An Odometry pose is its child frame's (the robot's base): it
    is carried to the image's frame through the tf tree when that connects the two, else taken as the camera's."""

    def __init__(self, track: Track, child: str | None, tree: TfTree | None):
        self.track, self.child, self.tree = track, child, tree

    def at(self, frame: str, stamp: int) -> np.ndarray | None:
        body = self.track.at(stamp)
        if body is None or not self.child or self.child == frame or self.tree is None \
                or not self.tree.connects(self.child, frame):
            return body
        mount = self.tree.transform(self.child, frame, stamp)
        return None if mount is None else body @ mount


def compose(tracks: list[Track], stamp: int) -> np.ndarray | None:
    result = np.eye(4)
    for track in tracks:
        step = track.at(stamp)
        if step is None:
            return None
        result = result @ step
    return result


def matrix(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from a translation (3,) and a unit quaternion (x, y, z, w)."""
    x, y, z, w = quaternion
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = translation
    return m


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions (4,), the short way round."""
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: lerp is exact to rounding and avoids dividing by sin(~0)
        q = (1 - a) * q0 + a * q1
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - a) * theta) * q0 + math.sin(a * theta) * q1) / math.sin(theta)


def to_episode(ros_pose: np.ndarray) -> np.ndarray:
    """A ROS camera-to-world (4, 4) in the episode convention: W T W^T with W = ROS_TO_HABITAT."""
    w = np.eye(4)
    w[:3, :3] = ROS_TO_HABITAT
    return w @ ros_pose @ w.T
