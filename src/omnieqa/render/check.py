"""`omnieqa render check`: render an OpenEQA episode's own perspective frames at the poses beside them and compare
with OpenEQA's `NNNNN-rgb.png` by PSNR and SSIM, which verifies the scene axes and pose conventions on real data."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..episode import load_openeqa
from ..images import read_image
from ..errors import ParameterError
from .errors import RenderError
from .openeqa import episode_scene_id, find_scene, index_scenes, scene_name
from .poses import POSE_FILE, check_rigid
from .rasterizer import Rasterizer
from .scene import load_scene

_SSIM_WINDOW, _SSIM_SIGMA = 11, 1.5  # Wang et al. (2004)
_K1, _K2, _RANGE = 0.01, 0.03, 255.0


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of two uint8 images of one shape; inf when they are equal."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0.0 else 10.0 * np.log10(_RANGE ** 2 / mse)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM of two uint8 (H, W) or (H, W, C) images: Wang et al.'s 11x11 Gaussian window (sigma 1.5),
    K1 = 0.01, K2 = 0.03, averaged over the windows that lie inside the image and over the channels."""
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} and {b.shape}")
    x = a.astype(np.float64).reshape(a.shape[0], a.shape[1], -1)
    y = b.astype(np.float64).reshape(x.shape)
    kernel = cv2.getGaussianKernel(_SSIM_WINDOW, _SSIM_SIGMA)
    r = _SSIM_WINDOW // 2

    def blur(image: np.ndarray) -> np.ndarray:
        # "valid" filtering: only centres whose window lies inside the image
        out = cv2.sepFilter2D(image, cv2.CV_64F, kernel, kernel, borderType=cv2.BORDER_CONSTANT)
        return out.reshape(image.shape)[r:image.shape[0] - r, r:image.shape[1] - r]

    c1, c2 = (_K1 * _RANGE) ** 2, (_K2 * _RANGE) ** 2
    values = []
    for k in range(x.shape[2]):
        xs, ys = np.ascontiguousarray(x[..., k]), np.ascontiguousarray(y[..., k])
        mx, my = blur(xs), blur(ys)
        vx, vy, cxy = blur(xs * xs) - mx * mx, blur(ys * ys) - my * my, blur(xs * ys) - mx * my
        values.append(np.mean((2 * mx * my + c1) * (2 * cxy + c2) / ((mx * mx + my * my + c1) * (vx + vy + c2))))
    return float(np.mean(values))


@dataclass(frozen=True)
class FrameCheck:
    number: int
    psnr: float
    ssim: float


def episode_scene(episode: Path, scenes_root: Path) -> Path:
    """The scene of an OpenEQA episode that has poses: from a state file's scene_id when there is one, else from
    the folder name (`000-hm3d-BFRyYbPCCPE` -> BFRyYbPCCPE)."""
    scene_id = episode_scene_id(episode)
    scene = find_scene(index_scenes(scenes_root), scene_id)
    if scene is None:
        raise RenderError(scenes_root, f"scene {scene_name(scene_id)} of episode {episode.name} not found "
                                       f"(looked for {scene_name(scene_id)}.glb below it)")
    return scene


def check_episode(episode: str | Path, scenes_root: str | Path, frames: int = 5, up: str = "z",
                  hfov: float = 90.0, gpu: bool = False) -> list[FrameCheck]:
    """PSNR and SSIM of `frames` evenly spaced frames of an OpenEQA episode against renders at their poses."""
    if frames < 1:
        raise ParameterError(f"--frames must be at least 1, not {frames}")
    ep = load_openeqa(episode, kind="perspective")
    posed = [f for f in ep.frames if f.pose is not None]
    if not posed:
        raise RenderError(ep.root, "no frame has a pose (NNNNN.txt beside NNNNN-rgb.png); extract the episode "
                                   "with OpenEQA's extract-frames.py without --rgb-only")
    picked = [posed[i] for i in np.unique(np.linspace(0, len(posed) - 1, frames).round().astype(int))]
    width, height = ep.size
    results = []
    with Rasterizer(load_scene(episode_scene(ep.root, Path(scenes_root)), up), gpu) as rasterizer:
        for frame in picked:
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = frame.pose.rotation, frame.pose.position
            check_rigid(frame.path.with_name(frame.path.name.replace("-rgb.png", ".txt")), pose)
            rendered = rasterizer.render(pose, width, height, hfov)
            reference = read_image(frame.path)
            number = int(POSE_FILE.match(frame.path.name.replace("-rgb.png", ".txt")).group(1))
            results.append(FrameCheck(number, psnr(rendered, reference), ssim(rendered, reference)))
    return results
