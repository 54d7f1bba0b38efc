"""ROS bags as frame streams: real bags written by rosbags' writers (ROS 1, ROS 2 sqlite3 and mcap, bare mcap),
sampling by header stamp, image encodings, tf and odometry poses in the episode convention, and bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from bag_writers import KINDS, BagWriter, rigid
from omnieqa.cli import app
from omnieqa.episode import Episode, Frame, Pose, drop_rotation_frames, load_episode
from omnieqa.errors import EpisodeError, ParameterError
from omnieqa.recordings.rosbag import describe_bag, is_bag, iter_bag_frames
from omnieqa.render.synthetic import box_room
from test_render_cli import WALK, write_poses

S = 1_000_000_000
T0 = 1_700_000_000 * S + 123_456_789  # an epoch stamp: seconds do not hold its nanoseconds in float64 exactly


def images(n: int, size=(48, 96), seed=0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (*size, 3), dtype=np.uint8) for _ in range(n)]


def image_bag(folder: Path, kind: str, frames, stamps, fmt="png", topic="/cam") -> Path:
    with BagWriter(folder, kind) as bag:
        for rgb, stamp in zip(frames, stamps):
            bag.write(topic, stamp, bag.compressed(stamp, rgb, fmt))
    return bag.path


def habitat_axes(ros_pose: np.ndarray) -> np.ndarray:
    """A ROS camera-to-world pose in the episode convention, built column by column from what the axes mean:
    the episode camera's +x (right) is ROS -y, its +y (up) ROS +z, its +z (backward) ROS -x; the world alike."""
    to_habitat = {"x": lambda v: -v[1], "y": lambda v: v[2], "z": lambda v: -v[0]}
    def world(v):  # a ROS world vector in habitat's world axes
        return np.array([to_habitat[a](v) for a in "xyz"])
    r = ros_pose[:3, :3]
    out = np.eye(4)
    out[:3, 0] = world(-r[:, 1])
    out[:3, 1] = world(r[:, 2])
    out[:3, 2] = world(-r[:, 0])
    out[:3, 3] = world(ros_pose[:3, 3])
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_png_bag_frames_equal_their_source_pixels(tmp_path, kind):
    frames = images(5)
    stamps = [T0 + i * S // 10 for i in range(5)]
    path = image_bag(tmp_path, kind, frames, stamps)
    assert is_bag(path)
    got = list(iter_bag_frames(path, fps=10.0, topic=None, world_frame=None, pose_topic=None))
    assert [f.stamp_ns for f in got] == stamps
    for frame, rgb in zip(got, frames):
        assert frame.image.dtype == np.uint8 and frame.image.shape == rgb.shape
        np.testing.assert_array_equal(frame.image, rgb)
        assert frame.pose is None
    info = describe_bag(path)
    assert info["kind"] == ("ros1" if kind == "ros1" else "ros2")
    assert info["topics"] == [{"name": "/cam", "type": "sensor_msgs/msg/CompressedImage", "count": 5,
                               "rate_hz": pytest.approx(10.0, rel=1e-6)}]
    assert info["start_s"] == pytest.approx(T0 / S) and info["duration_s"] == pytest.approx(0.4, abs=1e-6)


def test_jpeg_frames_decode_close_to_their_sources(tmp_path):
    smooth = [cv2.GaussianBlur(im, (0, 0), 3) for im in images(3)]
    path = image_bag(tmp_path, "sqlite3", smooth, [T0 + i * S for i in range(3)], fmt="jpeg")
    got = list(iter_bag_frames(path, 1.0, None, None, None))
    assert len(got) == 3
    for frame, rgb in zip(got, smooth):
        mse = np.mean((frame.image.astype(float) - rgb) ** 2)
        assert 10 * np.log10(255 ** 2 / mse) > 30


@pytest.mark.parametrize("encoding, channels, to_rgb", [
    ("rgb8", 3, lambda p: p), ("bgr8", 3, lambda p: p[..., ::-1]), ("rgba8", 4, lambda p: p[..., :3]),
    ("bgra8", 4, lambda p: p[..., 2::-1]), ("mono8", 1, lambda p: np.repeat(p, 3, axis=2))])
def test_raw_images_read_in_every_encoding_with_row_padding(tmp_path, encoding, channels, to_rgb):
    rng = np.random.default_rng(1)
    pixels = [rng.integers(0, 256, (10, 13, channels), dtype=np.uint8) for _ in range(2)]
    with BagWriter(tmp_path, "ros1") as bag:
        for i, p in enumerate(pixels):
            bag.write("/raw", T0 + i * S, bag.raw(T0 + i * S, p, encoding, pad=3))  # rows padded to step
    got = list(iter_bag_frames(bag.path, 1.0, None, None, None))
    for frame, p in zip(got, pixels):
        np.testing.assert_array_equal(frame.image, to_rgb(p))
        assert frame.image.flags.c_contiguous


def test_frames_are_sampled_by_header_stamp(tmp_path):
    offsets = [0.0, 0.3, 0.5, 1.2, 2.05, 3.0]  # irregular: the frame on screen at t is the last stamp <= t
    frames = images(len(offsets), size=(8, 16))
    stamps = [T0 + round(o * S) for o in offsets]
    with BagWriter(tmp_path, "mcap") as bag:
        for rgb, stamp, log in zip(frames, stamps, range(len(stamps))):
            bag.write("/cam", T0 + log, bag.compressed(stamp, rgb))  # log times say nothing about the stamps
    got = list(iter_bag_frames(bag.path, 1.0, None, None, None))
    assert [f.stamp_ns for f in got] == [stamps[0], stamps[2], stamps[3], stamps[5]]
    assert [f.timestamp for f in got] == [s / S for s in (stamps[0], stamps[2], stamps[3], stamps[5])]
    np.testing.assert_array_equal(got[1].image, frames[2])
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ParameterError, match="--fps"):
            next(iter_bag_frames(bag.path, bad, None, None, None))
    # a denser grid takes every frame, each once; a sparser one keeps the first
    assert len(list(iter_bag_frames(bag.path, 100.0, None, None, None))) == len(offsets)
    assert [f.stamp_ns for f in iter_bag_frames(bag.path, 0.25, None, None, None)] == [stamps[0]]


@pytest.mark.parametrize("fps, taken", [(1000.0, list(range(10))), (7.0, [0, 4, 8]), (3.2, [0, 9]), (2.9, [0])])
def test_the_last_frame_stays_on_screen_for_its_frame_period(tmp_path, fps, taken):
    stamps = [T0 + i * S // 30 for i in range(10)]  # 30 Hz: no stamp after the first lies on a 1 kHz grid
    path = image_bag(tmp_path, "ros1", images(10, size=(4, 8)), stamps)
    # on screen at t = i/fps: the last stamp <= t, the last frame until 10/30 s
    assert [f.stamp_ns for f in iter_bag_frames(path, fps, None, None, None)] == [stamps[i] for i in taken]


def test_tf_chain_is_composed_and_interpolated_at_the_image_stamp(tmp_path):
    camera = rigid(10, (0.2, 0.0, 1.1), axis=(0, 1, 0))  # the camera on its mast, tilted
    start, end = rigid(0, (1.0, 2.0, 0.0)), rigid(90, (3.0, 2.0, 0.0))
    messages = []
    with BagWriter(tmp_path, "ros1") as bag:
        bag.write("/tf_static", T0, bag.tf(T0, [("base_link", "camera", camera), ("map", "odom", rigid(0))]))
        bag.write("/tf", T0, bag.tf(T0, [("odom", "base_link", start)]))
        bag.write("/tf", T0 + 2 * S, bag.tf(T0 + 2 * S, [("odom", "base_link", end)]))
        for i, stamp in enumerate([T0 + S // 2, T0 + S, T0 + 3 * S]):  # the last lies after the tf data
            bag.write("/cam", stamp, bag.compressed(stamp, images(1, (8, 16), seed=i)[0]))
    got = list(iter_bag_frames(bag.path, 2.0, None, None, None, report=messages.append))
    assert len(got) == 3
    for frame, a in zip(got[:2], (0.25, 0.5)):
        body = rigid(90 * a, (1.0 + 2.0 * a, 2.0, 0.0))  # slerp of the yaw, lerp of the position
        np.testing.assert_allclose(frame.pose, habitat_axes(body @ camera), atol=1e-9)
    assert got[2].pose is None
    assert messages == [f"{bag.path}: 1 of 3 frames have no pose (their stamps lie outside the pose data)"]


def test_odometry_topic_gives_interpolated_poses(tmp_path):
    with BagWriter(tmp_path, "sqlite3") as bag:
        for i, yaw in enumerate([0, 60]):
            bag.write("/odom", T0 + i * S, bag.odometry(T0 + i * S, rigid(yaw, (i, 0, 0))))
        bag.write("/cam", T0 + S // 2, bag.compressed(T0 + S // 2, images(1, (8, 16))[0]))
    (frame,) = iter_bag_frames(bag.path, 1.0, None, None, "/odom")
    np.testing.assert_allclose(frame.pose, habitat_axes(rigid(30, (0.5, 0, 0))), atol=1e-9)


def test_a_pose_topic_of_the_robot_is_carried_to_the_camera_through_tf(tmp_path):
    mount = rigid(-30, (0.3, 0.1, 1.2))  # the camera on the robot, a static transform
    with BagWriter(tmp_path, "mcap") as bag:
        bag.write("/tf_static", T0, bag.tf(T0, [("base_link", "cam360", mount)]))
        for i, yaw in enumerate([0, 40]):
            bag.write("/odom", T0 + i * S, bag.odometry(T0 + i * S, rigid(yaw, (0, 2 * i, 0)), child="base_link"))
            bag.write("/pose", T0 + i * S, bag.pose_stamped(T0 + i * S, rigid(yaw, (0, 2 * i, 0))))
        bag.write("/cam", T0 + S // 4, bag.compressed(T0 + S // 4, images(1, (8, 16))[0], frame_id="cam360"))
    (frame,) = iter_bag_frames(bag.path, 1.0, None, None, "/odom")
    np.testing.assert_allclose(frame.pose, habitat_axes(rigid(10, (0, 0.5, 0)) @ mount), atol=1e-9)
    (frame,) = iter_bag_frames(bag.path, 1.0, None, None, "/pose")  # a PoseStamped names no body: the camera's
    np.testing.assert_allclose(frame.pose, habitat_axes(rigid(10, (0, 0.5, 0))), atol=1e-9)
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, None, "/imu"))
    assert message(err) == f"{bag.path}: has no pose topic '/imu' (Odometry or PoseStamped topics: /odom, /pose)"


def test_a_rendered_walk_carried_in_a_bag_gives_back_the_rendering_poses(tmp_path):
    """A scene of known truth: frames rendered at known poses, put in a bag with a tf tree (map -> base_link
    moving, base_link -> camera static) whose composition is the rendering pose in ROS axes."""
    room = tmp_path / "00800-TestRoom" / "TestRoom.glb"
    box_room(room)
    rendered = tmp_path / "rendered"
    result = CliRunner().invoke(app, ["render", "scene", str(room), "--poses", str(write_poses(tmp_path / "p", WALK)),
                                      "--out", str(rendered), "--width", "128"])
    assert result.exit_code == 0, result.output
    folder = load_episode(rendered)
    w = np.eye(4)
    w[:3, :3] = [[0, -1, 0], [0, 0, 1], [-1, 0, 0]]  # ROS axes in habitat's
    mast = rigid(-20, (0.1, -0.05, 0.9), axis=(1, 1, 0) / np.sqrt(2))
    stamps = [T0 + i * S for i in range(len(WALK))]
    with BagWriter(tmp_path, "mcap") as bag:
        bag.write("/tf_static", T0, bag.tf(T0, [("base_link", "cam360", mast)]))
        for pose, stamp, frame in zip(WALK, stamps, folder):
            ros = w.T @ pose @ w  # the camera-to-world pose in ROS axes
            bag.write("/tf", stamp, bag.tf(stamp, [("map", "base_link", ros @ np.linalg.inv(mast))]))
            rgb = cv2.cvtColor(cv2.imread(str(frame.path)), cv2.COLOR_BGR2RGB)
            bag.write("/theta", stamp, bag.compressed(stamp, rgb, frame_id="cam360"))
    got = list(iter_bag_frames(bag.path, 1.0, None, None, None))
    for frame, pose, source in zip(got, WALK, folder):
        np.testing.assert_allclose(frame.pose, pose, atol=1e-6)
        np.testing.assert_allclose(frame.pose[:3, 3], source.pose.position, atol=1e-6)
        np.testing.assert_array_equal(frame.image, cv2.cvtColor(cv2.imread(str(source.path)), cv2.COLOR_BGR2RGB))
    from_bag = Episode(name="bag", root=tmp_path, kind="equirect", size=folder.size, frames=tuple(
        Frame(i, source.path, Pose.from_matrix(f.pose), f.timestamp) for i, (f, source) in enumerate(zip(got, folder))))
    assert [f.index for f in drop_rotation_frames(from_bag).episode] == \
        [f.index for f in drop_rotation_frames(folder).episode] == [0, 2, 3]


# -- bad input ---------------------------------------------------------------------------------------------------

def two_topic_bag(tmp_path) -> Path:
    with BagWriter(tmp_path, "sqlite3") as bag:
        rgb = images(1, (8, 16))[0]
        bag.write("/front", T0, bag.compressed(T0, rgb))
        bag.write("/back", T0, bag.raw(T0, rgb, "rgb8"))
    return bag.path


def message(exc_info) -> str:
    text = str(exc_info.value)
    assert "\n" not in text and isinstance(exc_info.value, EpisodeError)
    return text


def test_several_image_topics_need_a_topic_and_an_unknown_one_lists_them(tmp_path):
    path = two_topic_bag(tmp_path)
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(path, 1.0, None, None, None))
    assert message(err) == f"{path}: has several image topics (/back, /front); pick one with --topic"
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(path, 1.0, "/left", None, None))
    assert message(err) == f"{path}: has no image topic '/left' (image topics: /back, /front)"
    assert next(iter_bag_frames(path, 1.0, "/back", None, None)).image.shape == (8, 16, 3)


def test_a_bag_without_images_or_with_an_empty_image_topic_is_refused(tmp_path):
    with BagWriter(tmp_path, "ros1", name="tf_only") as bag:
        bag.write("/tf", T0, bag.tf(T0, [("map", "base_link", rigid())]))
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, None, None))
    assert message(err) == f"{bag.path}: has no image topic (sensor_msgs/Image or sensor_msgs/CompressedImage)"
    with BagWriter(tmp_path, "mcap", name="empty") as bag:
        bag.conns["/cam"] = bag.writer.add_connection("/cam", "sensor_msgs/msg/Image", typestore=bag.store)
        bag.write("/tf", T0, bag.tf(T0, [("map", "base_link", rigid())]))
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, None, None))
    assert message(err) == f"{bag.path}: image topic /cam has no messages"


@pytest.mark.parametrize("build, named", [
    (lambda bag: bag.raw(T0, np.zeros((4, 8, 2), np.uint8), "16UC1"), "image encoding '16UC1' is not supported "
                                                                      "(rgb8, bgr8, rgba8, bgra8, mono8)"),
    (lambda bag: bag.compressed(T0, np.zeros((4, 8, 3), np.uint8), "tiff"), "compressed image format 'tiff' is "
                                                                          "not supported (jpeg, png)")])
def test_unsupported_encodings_are_refused_by_name(tmp_path, build, named):
    with BagWriter(tmp_path, "ros1") as bag:
        bag.write("/cam", T0, build(bag))
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, None, None))
    assert message(err) == f"{bag.path}: {named}"


def test_a_tf_tree_that_does_not_connect_the_frames_names_both(tmp_path):
    with BagWriter(tmp_path, "sqlite3") as bag:
        bag.write("/tf", T0, bag.tf(T0, [("map", "base_link", rigid()), ("rig", "cam360", rigid())]))
        bag.write("/cam", T0, bag.compressed(T0, images(1, (8, 16))[0], frame_id="cam360"))
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, None, None))
    assert message(err) == f"{bag.path}: the tf tree does not connect 'map' and the image frame 'cam360'"
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(bag.path, 1.0, None, "world", None))
    assert message(err) == (f"{bag.path}: the tf tree does not connect 'world' and the image frame 'cam360'; "
                            "frames in the tree: base_link, cam360, map, rig")
    # with no map the world is odom
    with BagWriter(tmp_path, "ros1", name="odom") as bag:
        bag.write("/tf", T0, bag.tf(T0, [("odom", "cam360", rigid(0, (1, 2, 3)))]))
        bag.write("/cam", T0, bag.compressed(T0, images(1, (8, 16))[0], frame_id="cam360"))
    (frame,) = iter_bag_frames(bag.path, 1.0, None, None, None)
    np.testing.assert_allclose(frame.pose[:3, 3], [-2, 3, -1])


@pytest.mark.parametrize("kind", ["ros1", "mcap", "bare-mcap", "sqlite3"])
def test_a_truncated_bag_yields_the_frames_before_the_damage_then_says_where_it_stopped(tmp_path, kind):
    frames = images(12)
    stamps = [T0 + i * S for i in range(12)]
    path = image_bag(tmp_path, kind, frames, stamps)
    data_file = path if path.is_file() else next(path.glob("*.mcap" if kind == "mcap" else "*.db3"))
    data = data_file.read_bytes()
    data_file.write_bytes(data[:len(data) // 2])
    got = []
    with pytest.raises(EpisodeError) as err:
        for frame in iter_bag_frames(path, 1.0, None, None, None):
            got.append(frame)
    assert 3 <= len(got) < 12
    for frame, rgb in zip(got, frames):
        np.testing.assert_array_equal(frame.image, rgb)
    last = got[-1].stamp_ns
    assert message(err).startswith(f"{path}: is truncated or corrupt: reading stopped after {len(got)} messages on "
                                   f"/cam (at log time {last / S:.3f} s)")
    assert describe_bag(path)["topics"][0]["count"] == len(got)  # what inspect shows: the intact messages


def test_a_damaged_sqlite_bag_or_metadata_is_refused_in_one_line(tmp_path):
    path = image_bag(tmp_path, "sqlite3", images(12), [T0 + i * S for i in range(12)])
    db = next(path.glob("*.db3"))
    db.write_bytes(b"not a database" + db.read_bytes()[14:])
    with pytest.raises(EpisodeError) as err:
        next(iter_bag_frames(path, 1.0, None, None, None))
    assert message(err).startswith(f"{path}: cannot be opened: truncated or corrupt (")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    with pytest.raises(EpisodeError) as err:
        describe_bag(garbage)
    assert message(err).startswith(f"{garbage}: cannot be opened: truncated or corrupt (")
    (path / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    with pytest.raises(EpisodeError) as err:
        describe_bag(path)
    assert message(err).startswith(f"{path}: cannot be opened: truncated or corrupt (")


def test_a_corrupt_message_is_named_after_the_frames_before_it(tmp_path):
    with BagWriter(tmp_path, "ros1") as bag:
        good = images(2, (8, 16))
        for i, rgb in enumerate(good):
            bag.write("/cam", T0 + i * S, bag.compressed(T0 + i * S, rgb))
        bag.writer.write(bag.conns["/cam"], T0 + 2 * S, b"\x01\x02")  # not a CompressedImage
    got = []
    with pytest.raises(EpisodeError) as err:
        for frame in iter_bag_frames(bag.path, 1.0, None, None, None):
            got.append(frame)
    assert len(got) == 2
    assert message(err).startswith(f"{bag.path}: message 2 on /cam (log time {(T0 + 2 * S) / S:.3f} s) is corrupt (")
