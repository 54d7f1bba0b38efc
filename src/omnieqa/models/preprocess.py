"""Image preprocessing of transformers checkpoints, done in torch on the model's device.

The checkpoint's image-processor config (size, crop, resample, rescale, mean/std) is read from its folder and
applied to whole batches with `F.interpolate(antialias=True)`, which follows PIL's filters closely (within a few
thousandths after normalisation) and runs on the GPU, where PIL would be the bottleneck of ingest.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

_RESAMPLE = {0: "nearest", 1: "bicubic", 2: "bilinear", 3: "bicubic", 4: "bilinear", 5: "bicubic"}


@dataclass(frozen=True)
class ImageTransform:
    """Resize to `size` (h, w) or so the shorter side is `shortest_edge`, centre-crop `crop`, rescale, normalise."""

    size: tuple[int, int] | None
    shortest_edge: int | None
    crop: tuple[int, int] | None
    mode: str
    rescale: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    @classmethod
    def from_processor(cls, processor) -> "ImageTransform":
        """From a transformers image processor (BlipImageProcessor, CLIPImageProcessor, SiglipImageProcessor)."""
        size = dict(getattr(processor, "size", None) or {})
        crop = dict(getattr(processor, "crop_size", None) or {}) if getattr(processor, "do_center_crop", False) else {}
        resample = getattr(processor, "resample", 3)
        mode = _RESAMPLE.get(int(resample) if resample is not None else 3, "bicubic")
        rescale = float(processor.rescale_factor) if getattr(processor, "do_rescale", True) else 1.0
        normalise = getattr(processor, "do_normalize", True)
        mean = tuple(processor.image_mean) if normalise else (0.0, 0.0, 0.0)
        std = tuple(processor.image_std) if normalise else (1.0, 1.0, 1.0)
        return cls(size=(size["height"], size["width"]) if "height" in size else None,
                   shortest_edge=size.get("shortest_edge"), crop=(crop["height"], crop["width"]) if crop else None,
                   mode=mode, rescale=rescale, mean=mean, std=std)

    def __call__(self, views: Sequence[np.ndarray], device: torch.device,
                 dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(N, 3, h, w) pixel values of uint8 (H, W, 3) RGB views."""
        shapes = {v.shape for v in views}
        if len(shapes) == 1:
            return self._batch(torch.from_numpy(np.stack(views)).to(device), dtype)
        return torch.cat([self._batch(torch.from_numpy(v[None]).to(device), dtype) for v in views])

    def _batch(self, images: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float()
        h, w = x.shape[-2:]
        if self.size is not None:
            target = self.size
        elif self.shortest_edge is not None:
            s = self.shortest_edge
            target = (s, max(1, round(w * s / h))) if h <= w else (max(1, round(h * s / w)), s)
        else:
            target = (h, w)
        if target != (h, w):
            x = F.interpolate(x, size=target, mode=self.mode, antialias=self.mode != "nearest",
                              align_corners=False if self.mode != "nearest" else None)
            x = x.clamp(0, 255)  # PIL resizes uint8 and so clips the bicubic overshoot
        if self.crop is not None:
            ch, cw = self.crop
            top, left = (x.shape[-2] - ch) // 2, (x.shape[-1] - cw) // 2
            x = x[..., top:top + ch, left:left + cw]
        mean = torch.tensor(self.mean, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=x.device).view(1, 3, 1, 1)
        return ((x * self.rescale - mean) / std).to(dtype)
