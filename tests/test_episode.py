"""Episodes: loaders, kind detection and the w/o-rotation filter."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from omnieqa.episode import (Pose, classify_frame, drop_rotation_frames, load_episode, load_folder,
                             load_openeqa)
from omnieqa.errors import EpisodeError, ImageError
from omnieqa.images import write_image


def _frame(path: Path, w: int = 64, h: int = 32, value: int = 0) -> Path:
    return write_image(path, np.full((h, w, 3), value, np.uint8))


def _pose_matrix(position, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    m = np.eye(4)
    m[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    m[:3, 3] = position
    return m


def _openeqa_episode(root: Path, positions, yaws=None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i, pos in enumerate(positions):
        _frame(root / f"{i:05d}-rgb.png", value=i)
        _frame(root / f"{i:05d}-depth.png", w=16, h=16)
        np.savetxt(root / f"{i:05d}.txt", _pose_matrix(pos, 0 if yaws is None else yaws[i]))
    return root


def test_folder_is_in_natural_order_and_mixes_suffixes(tmp_path):
    for name in ["f10.png", "f2.jpg", "f1.webp", "F3.jpeg", "notes.txt"]:
        if name.endswith(".txt"):
            (tmp_path / name).write_text("not a frame")
        else:
            _frame(tmp_path / name)
    episode = load_folder(tmp_path)
    assert [f.path.name for f in episode] == ["f1.webp", "f2.jpg", "F3.jpeg", "f10.png"]
    assert [f.index for f in episode] == [0, 1, 2, 3]
    assert episode.kind == "equirect" and episode.size == (64, 32)


def test_kind_is_detected_and_can_be_overridden(tmp_path):
    _frame(tmp_path / "a.png", w=160, h=90)
    assert load_folder(tmp_path).kind == "perspective"
    with pytest.raises(ImageError, match=r"a\.png.*160x90, not 2:1"):
        load_folder(tmp_path, kind="equirect")
    other = tmp_path / "pano"
    _frame(other / "a.png", w=200, h=100)
    assert load_folder(other).kind == "equirect"
    assert load_folder(other, kind="perspective").kind == "perspective"
    assert classify_frame((2047, 1024)) == "equirect" and classify_frame((1920, 1080)) == "perspective"


def test_frames_of_different_sizes_are_refused(tmp_path):
    _frame(tmp_path / "0.png", w=64, h=32)
    _frame(tmp_path / "1.png", w=128, h=64)
    with pytest.raises(EpisodeError, match=r"1\.png.*128x64.*first frame 0\.png is 64x32"):
        load_folder(tmp_path)


def test_openeqa_layout_reads_poses(tmp_path):
    positions = [(0, 0, 0), (0.25, 0, 0), (0.5, 0, 1.0)]
    root = _openeqa_episode(tmp_path / "ep", positions, yaws=[0, 30, 60])
    episode = load_episode(root)
    assert [f.path.name for f in episode] == ["00000-rgb.png", "00001-rgb.png", "00002-rgb.png"]
    for frame, pos, yaw in zip(episode, positions, [0, 30, 60]):
        np.testing.assert_allclose(frame.pose.position, pos)
        np.testing.assert_allclose(frame.pose.rotation, _pose_matrix(pos, yaw)[:3, :3], atol=1e-12)
    assert load_openeqa(root).frames[1].pose is not None


def test_bad_pose_files_name_the_file(tmp_path):
    root = _openeqa_episode(tmp_path / "ep", [(0, 0, 0), (1, 0, 0)])
    (root / "00001.txt").write_text("1 2 3")
    with pytest.raises(EpisodeError, match=r"00001\.txt.*3 numbers; expected 16"):
        load_episode(root)
    (root / "00001.txt").write_text("a b c d\n" * 4)
    with pytest.raises(EpisodeError, match=r"00001\.txt.*other than numbers"):
        load_episode(root)


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(EpisodeError, match="episode folder not found"):
        load_episode(tmp_path / "nope")
    with pytest.raises(EpisodeError, match="no frames found"):
        load_episode(tmp_path)
    (tmp_path / "file.png").write_bytes(b"")
    with pytest.raises(EpisodeError, match="is a file"):
        load_episode(tmp_path / "file.png")


def test_rotation_filter_keeps_first_frame_of_each_position(tmp_path):
    # Walk: turn three times at the start, move, turn twice, move twice, turn once; positions in metres.
    positions = [(0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                 (0.25, 0, 0), (0.25, 0, 0), (0.26, 0, 0.01),
                 (0.5, 0, 0), (0.75, 0, 0), (0.75, 0, 0)]
    yaws = [0, 30, 60, 90, 90, 120, 150, 150, 150, 180]
    episode = load_episode(_openeqa_episode(tmp_path / "walk", positions, yaws))
    result = drop_rotation_frames(episode, tolerance=0.05)
    assert [f.index for f in result.episode] == [0, 4, 7, 8]
    assert (result.kept, result.total, result.dropped) == (4, 10, 6)
    assert "kept 4 of 10" in result.summary()
    tight = drop_rotation_frames(episode, tolerance=0.001)
    assert [f.index for f in tight.episode] == [0, 4, 6, 7, 8]


def test_rotation_filter_needs_poses(sample_episode_dir):
    with pytest.raises(EpisodeError, match="has no pose"):
        drop_rotation_frames(load_episode(sample_episode_dir))


def test_pose_matrix_shape_is_checked():
    with pytest.raises(ValueError, match="4x4"):
        Pose.from_matrix(np.eye(3))


def test_sample_episode_loads(sample_episode_dir, tmp_path):
    episode = load_episode(sample_episode_dir)
    assert len(episode) == 5 and episode.kind == "equirect" and episode.size == (1024, 512)
    copy = shutil.copytree(sample_episode_dir, tmp_path / "copy")
    assert [f.path.name for f in load_episode(copy)] == [f.path.name for f in episode]
