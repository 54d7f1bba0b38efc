"""`omnieqa render scene|openeqa|check` end to end on synthetic scenes, and the PSNR/SSIM of the self-check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.episode import drop_rotation_frames, load_episode
from omnieqa.evaluation.openeqa import load_setting
from omnieqa.render.check import check_episode, psnr, ssim
from omnieqa.render.synthetic import box_room
from test_render_poses import axis_angle_quaternion, write_states

runner = CliRunner()


@pytest.fixture(scope="module")
def scenes_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    box_room(root / "00800-TestRoom" / "TestRoom.glb")  # laid out as the hm3d-val-glb-v0.2 download
    return root


@pytest.fixture(scope="module")
def room(scenes_root):
    return scenes_root / "00800-TestRoom" / "TestRoom.glb"


def write_poses(folder: Path, poses) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, pose in enumerate(poses):
        np.savetxt(folder / f"{i:05d}.txt", pose, fmt="%.6f")
    return folder


def yaw_pose(position, yaw_deg: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], _ = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))
    pose[:3, 3] = position
    return pose


# a walk: two frames turning in place, then two steps
WALK = [yaw_pose([0, 1.5, 0], 0), yaw_pose([0, 1.5, 0], 30), yaw_pose([0.5, 1.5, 0], 30), yaw_pose([1.0, 1.5, 0.2], 60)]


def one_line_error(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    return lines[0]


def test_render_scene_writes_an_openeqa_episode_that_loads_with_poses(room, tmp_path):
    poses = write_poses(tmp_path / "poses", WALK)
    out = tmp_path / "episode"
    result = runner.invoke(app, ["render", "scene", str(room), "--poses", str(poses), "--out", str(out),
                                 "--width", "256"])
    assert result.exit_code == 0, result.output
    assert "4 frames rendered, 0 already there" in result.output
    episode = load_episode(out)
    assert episode.kind == "equirect" and episode.size == (256, 128) and len(episode) == 4
    for frame, pose in zip(episode, WALK):
        np.testing.assert_allclose(frame.pose.rotation, pose[:3, :3], atol=1e-6)
        np.testing.assert_allclose(frame.pose.position, pose[:3, 3], atol=1e-6)
    kept = drop_rotation_frames(episode)
    assert [f.index for f in kept.episode] == [0, 2, 3]  # the turn in place is dropped
    assert not list(out.glob(".*"))  # no temporary files left
    # resumable: finished frames are skipped, a missing one is rendered again identically
    first = (out / "00002-rgb.png").read_bytes()
    (out / "00002-rgb.png").unlink()
    result = runner.invoke(app, ["render", "scene", str(room), "--poses", str(poses), "--out", str(out),
                                 "--width", "256"])
    assert "1 frames rendered, 3 already there" in result.output
    assert (out / "00002-rgb.png").read_bytes() == first


def test_render_scene_from_openeqa_state_files(room, tmp_path):
    states = tmp_path / "states"
    write_states(states, [([0, 0.2, 0], axis_angle_quaternion([0, 1, 0], 0.4), 1.3)])
    out = tmp_path / "ep"
    result = runner.invoke(app, ["render", "scene", str(room), "--poses", str(states), "--out", str(out),
                                 "--perspective", "64x36"])
    assert result.exit_code == 0, result.output
    episode = load_episode(out)
    assert episode.kind == "perspective" and episode.size == (64, 36)
    np.testing.assert_allclose(episode[0].pose.position, [0, 1.5, 0], atol=1e-6)


@pytest.mark.parametrize("case", ["missing scene", "basis", "malformed pose", "non-rigid pose", "bad pickle",
                                  "bad size"])
def test_bad_inputs_give_one_line_errors_and_no_frame(room, tmp_path, case):
    scene, poses = room, write_poses(tmp_path / "poses", WALK[:2])
    extra: list[str] = []
    if case == "missing scene":
        scene, expected = tmp_path / "nope.glb", "scene file not found"
    elif case == "basis":
        scene = tmp_path / "TestRoom.basis.glb"
        shutil.copy(room, scene)
        expected = "hm3d-val-glb-v0.2"
    elif case == "malformed pose":
        (poses / "00001.txt").write_text("1 0 0 0\n0 1 0 0\nx y z w\n0 0 0 1\n")
        expected = "00001.txt: pose file holds something other than numbers"
    elif case == "non-rigid pose":
        np.savetxt(poses / "00001.txt", WALK[1] @ np.diag([1.0, 2.0, 1.0, 1.0]), fmt="%.6f")
        expected = "00001.txt: is not a rigid camera-to-world pose"
    elif case == "bad pickle":
        (poses / "00002.pkl").write_bytes(b"cposix\nsystem\n(Vtouch " + str(tmp_path / "ran").encode() + b"\ntR.")
        expected = "00002.pkl: refusing to unpickle posix.system"
    else:
        extra, expected = ["--perspective", "64by36"], "--perspective takes WIDTHxHEIGHT"
    out = tmp_path / "out"
    result = runner.invoke(app, ["render", "scene", str(scene), "--poses", str(poses), "--out", str(out),
                                 "--width", "64", *extra])
    assert expected in one_line_error(result)
    assert not (tmp_path / "ran").exists()
    assert not out.exists() or not list(out.iterdir())


def test_render_openeqa_maps_state_scene_paths_and_reports_missing_scenes_once(scenes_root, tmp_path):
    questions = json.loads((Path(__file__).parents[1] / "src/omnieqa/evaluation/data/open-eqa-v0.json").read_text())
    episodes = sorted({q["episode_history"] for q in questions if q["episode_history"].startswith("hm3d-v0/")})[:3]
    states = tmp_path / "states"
    for k, episode in enumerate(episodes):
        scene = "TestRoom" if k < 2 else "Elsewhere"  # OpenEQA's cluster path, not ours (open-eqa issue #26)
        write_states(states / episode, [([0, 0.2, 0], (1, 0, 0, 0), 1.3), ([1, 0.2, 0], (1, 0, 0, 0), 1.3)],
                     scene_id=f"/datasets01/hm3d/090121/val/00800-{scene}/{scene}.basis.glb")
    out = tmp_path / "frames"
    args = ["render", "openeqa", "--states-root", str(states), "--scenes-root", str(scenes_root), "--out", str(out),
            "--width", "64", *[a for e in episodes for a in ("--episode", e)]]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    n_questions = sum(q["episode_history"] == episodes[2] for q in questions)
    assert result.output.count("scene Elsewhere not found") == 1
    assert f"1 episodes ({episodes[2]}), {n_questions} questions" in result.output
    assert "2 episodes: 4 frames rendered, 0 already there, 1 episodes missing" in result.output
    no_rotation = load_setting(out, episodes[0], "no-rotation")  # what `eval run --frames-root` reads
    assert no_rotation.kind == "equirect" and len(no_rotation) == 2
    again = runner.invoke(app, args)
    assert "0 frames rendered, 4 already there" in again.output
    sharded = tmp_path / "shard"
    result = runner.invoke(app, [*args[:7], str(sharded), *args[8:], "--shard", "1/2"])
    assert result.exit_code == 0, result.output
    assert sorted(p.parent.name for p in sharded.glob("hm3d-v0/*/00000-rgb.png")) == [Path(episodes[1]).name]
    same = runner.invoke(app, [*args[:7], str(states), *args[8:]])
    assert "--out must differ from --states-root" in one_line_error(same)


def test_psnr_and_ssim_against_direct_formulas():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (21, 26, 3)).astype(np.uint8)
    b = np.clip(a.astype(np.int32) + rng.integers(-40, 41, a.shape), 0, 255).astype(np.uint8)
    c = np.clip(a.astype(np.int32) + 3, 0, 255).astype(np.uint8)
    assert psnr(a, a) == float("inf")
    mask = a < 253
    assert psnr(a[mask], c[mask]) == pytest.approx(20 * np.log10(255 / 3))
    # SSIM from its definition, window by window (Wang et al. 2004: 11x11 Gaussian, sigma 1.5)
    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5 ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    values = []
    for ch in range(3):
        x, y = a[..., ch].astype(np.float64), b[..., ch].astype(np.float64)
        for i in range(x.shape[0] - 10):
            for j in range(x.shape[1] - 10):
                px, py = x[i:i + 11, j:j + 11], y[i:i + 11, j:j + 11]
                mx, my = (w * px).sum(), (w * py).sum()
                vx, vy = (w * (px - mx) ** 2).sum(), (w * (py - my) ** 2).sum()
                cov = (w * (px - mx) * (py - my)).sum()
                values.append((2 * mx * my + c1) * (2 * cov + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2)))
    assert ssim(a, b) == pytest.approx(np.mean(values), abs=1e-9)
    assert ssim(a, a) == pytest.approx(1.0)


def test_render_check_compares_renders_with_the_episode_frames(scenes_root, room, tmp_path):
    episode = tmp_path / "hm3d-v0" / "000-hm3d-TestRoom"
    poses = write_poses(tmp_path / "poses", WALK)
    runner.invoke(app, ["render", "scene", str(room), "--poses", str(poses), "--out", str(episode),
                        "--perspective", "96x54"])
    result = runner.invoke(app, ["render", "check", str(episode), "--scenes-root", str(scenes_root), "--frames", "2"])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert lines[0].startswith("00000") and lines[1].startswith("00003") and "PSNR    inf dB  SSIM 1.0000" in lines[0]
    for pose_file in episode.glob("*.txt"):  # poses off by 0.4 m and 15 degrees: the check must notice
        np.savetxt(pose_file, yaw_pose([0.4, 0, 0], 15) @ np.loadtxt(pose_file), fmt="%.6f")
    shifted = check_episode(episode, scenes_root, frames=4)
    assert all(r.psnr < 25 and r.ssim < 0.9 for r in shifted), shifted
    result = runner.invoke(app, ["render", "check", str(episode), "--scenes-root", str(tmp_path / "poses")])
    assert "scene TestRoom of episode 000-hm3d-TestRoom not found" in one_line_error(result)


def test_render_openeqa_and_check_work_from_extracted_pose_files_alone(room, tmp_path):
    """OpenEQA's state archive is gone; what survives are extract-frames.py's folders of NNNNN-rgb.png and
    NNNNN.txt. Their scene is the HM3D id in the episode's name."""
    episode = "hm3d-v0/000-hm3d-BFRyYbPCCPE"  # an episode of the shipped question set
    scenes = tmp_path / "scenes"
    (scenes / "00800-BFRyYbPCCPE").mkdir(parents=True)
    shutil.copy(room, scenes / "00800-BFRyYbPCCPE" / "BFRyYbPCCPE.glb")
    extracted = tmp_path / "frames" / episode  # as extract-frames.py leaves it: pinhole frames and their poses
    result = runner.invoke(app, ["render", "scene", str(room), "--poses", str(write_poses(tmp_path / "p", WALK)),
                                 "--out", str(extracted), "--perspective", "96x54"])
    assert result.exit_code == 0, result.output
    (extracted / "render.json").unlink()
    assert not list(extracted.glob("*.pkl"))
    out = tmp_path / "frames-360"
    result = runner.invoke(app, ["render", "openeqa", "--states-root", str(tmp_path / "frames"), "--scenes-root",
                                 str(scenes), "--out", str(out), "--width", "64", "--episode", episode])
    assert result.exit_code == 0, result.output
    assert "1 episodes: 4 frames rendered" in result.output
    direct = tmp_path / "direct"
    runner.invoke(app, ["render", "scene", str(room), "--poses", str(extracted), "--out", str(direct),
                        "--width", "64"])
    for number in range(len(WALK)):  # the same frames as rendering the named scene at those poses directly
        assert (out / episode / f"{number:05d}-rgb.png").read_bytes() == (direct / f"{number:05d}-rgb.png").read_bytes()
    result = runner.invoke(app, ["render", "check", str(extracted), "--scenes-root", str(scenes), "--frames", "2"])
    assert result.exit_code == 0, result.output
    assert "PSNR    inf dB  SSIM 1.0000" in result.output.splitlines()[0]
