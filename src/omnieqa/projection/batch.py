"""Torch path: project a batch of equirectangular frames to cube faces (or any layout's views) on any device with
`grid_sample`.

It samples the same cached map as the OpenCV path (`maps.views_map`), so both agree up to rounding.
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F

from .maps import CUBE_ANGLES, check_interpolation, views_map

_MODES = {"nearest": "nearest", "bilinear": "bilinear", "bicubic": "bicubic"}
_PAD = 2  # columns wrapped onto each side: enough for the 4-tap bicubic kernel at the seam


@lru_cache(maxsize=16)
def _grid(src_h: int, src_w: int, angles: tuple, face_size: int, interpolation: str, device: torch.device,
          dtype: torch.dtype) -> torch.Tensor:
    smap = views_map(src_h, src_w, angles, face_size, interpolation)
    x = torch.from_numpy(smap.x.copy())
    y = torch.from_numpy(smap.y.copy())
    # grid_sample with align_corners=False puts pixel k's centre at (2k + 1) / n - 1.
    gx = (2.0 * (x + _PAD) + 1.0) / (src_w + 2 * _PAD) - 1.0
    gy = (2.0 * y + 1.0) / src_h - 1.0
    return torch.stack([gx, gy], dim=-1)[None].to(device=device, dtype=dtype)


def project_cubemap_batch(frames: torch.Tensor, face_size: int, interpolation: str = "bilinear",
                          angles: tuple[tuple[float, float, float], ...] = CUBE_ANGLES) -> torch.Tensor:
    """Cube faces (or the square views of `angles`, (yaw, pitch, fov) degrees each) of a batch of 2:1
    equirectangular frames, on the frames' device.

    frames: (B, H, W, C) uint8 (the NumPy layout) or (B, C, H, W) floating point.
    Returns (B, V, C, face_size, face_size) float32 (or the input's floating dtype) in the input's value range,
    V = len(angles), views in the order of `angles` (FACES order by default).
    """
    check_interpolation(interpolation)
    if frames.ndim != 4:
        raise ValueError(f"frames must be a 4-d batch, got shape {tuple(frames.shape)}")
    if frames.dtype == torch.uint8:
        frames = frames.permute(0, 3, 1, 2).float()
    elif not frames.is_floating_point():
        raise ValueError(f"frames must be uint8 (B, H, W, C) or floating (B, C, H, W), got {frames.dtype}")
    b, c, h, w = frames.shape
    if w != 2 * h:
        raise ValueError(f"equirectangular frames must be twice as wide as high, got {w}x{h}")
    padded = F.pad(frames, (_PAD, _PAD, 0, 0), mode="circular")
    angles = tuple((float(y), float(p), float(f)) for y, p, f in angles)
    grid = _grid(h, w, angles, int(face_size), interpolation, frames.device, frames.dtype).expand(b, -1, -1, -1)
    out = F.grid_sample(padded, grid, mode=_MODES[interpolation], padding_mode="border", align_corners=False)
    return out.view(b, c, len(angles), face_size, face_size).permute(0, 2, 1, 3, 4)
