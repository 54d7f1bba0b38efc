"""CLIP and SigLIP relevance: cosine similarity of the image and question embeddings.

The image embedding (the projected, L2-normalised pooled output) is both the feature kept per view and the
diversity embedding. SigLIP's probability is its own sigmoid, sigmoid(exp(t) cos + b). CLIP has none of its own
(its softmax is over a batch of texts, not a match probability): its probability is a logistic map of the cosine
fitted on labelled evidence (`calibration.py`), read from `omnieqa_calibration.json` in the checkpoint folder
or the packaged table (`python benchmarks/calibrate.py --model clip:local:<folder>` writes the former). A checkpoint
with no fitted map has no probability, and thresholds then apply to the cosine itself. Likewise MMR weighs a
CLIP's fitted redundancy map (`omnieqa_redundancy.json`, written by the same command) when it has one, else the
cosine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .base import Features, Scores, batches, l2_normalise, pick_device
from .calibration import calibration_for
from .hub import checkpoint_identity, load_pretrained

FEATURE_FORMAT = 1  # the version of what `encode` returns; bump it when that changes, so old memories rebuild
from .preprocess import ImageTransform
from .spec import Source


def _pooled(output) -> torch.Tensor:
    # transformers 5 returns a model output whose pooler_output is the projected embedding; 4.x a tensor.
    return output if isinstance(output, torch.Tensor) else output.pooler_output


class _DualEncoderRelevance:
    feature_keys = ("image",)
    state_keys: tuple[str, ...] = ()
    embedding_key = "image"
    redundancy = None
    model_class = ""
    kind = ""
    text_padding = "longest"

    def __init__(self, source: str, device=None, dtype: torch.dtype | None = None, encode_batch: int | None = None):
        import transformers

        self.device = pick_device(device)
        self.dtype = dtype or (torch.float16 if self.device.type == "cuda" else torch.float32)
        self.source = source
        self.spec = f"{self.kind}:{Source.loaded(source)}"
        cls = getattr(transformers, self.model_class)
        self.model = load_pretrained(cls, source, dtype=self.dtype).to(self.device).eval()
        self.tokenizer = load_pretrained(transformers.AutoTokenizer, source)
        self.transform = ImageTransform.from_processor(load_pretrained(transformers.AutoImageProcessor, source))
        self.encode_batch = encode_batch or (128 if self.device.type == "cuda" else 32)
        self._weights = checkpoint_identity(source, getattr(self.model.config, "_commit_hash", None))

    def describe(self) -> dict:
        return {"kind": self.kind, "weights": self._weights, "dtype": str(self.dtype).removeprefix("torch."),
                "device": self.device.type, "feature_format": FEATURE_FORMAT}

    @torch.inference_mode()
    def encode(self, views: Sequence[np.ndarray]) -> Features:
        """{"image": (N, D) float32 L2-normalised image embeddings}, on CPU."""
        out = []
        for chunk in batches(len(views), self.encode_batch):
            pixels = self.transform(views[chunk], self.device, self.dtype)
            out.append(l2_normalise(_pooled(self.model.get_image_features(pixel_values=pixels))).cpu())
        return {"image": torch.cat(out)}

    @torch.inference_mode()
    def text_embeddings(self, questions: Sequence[str]) -> torch.Tensor:
        max_len = self.model.config.text_config.max_position_embeddings
        tokens = self.tokenizer(list(questions), padding=self.text_padding, truncation=True, max_length=max_len,
                                return_tensors="pt")
        tokens = {k: v.to(self.device) for k, v in tokens.items() if k in ("input_ids", "attention_mask")}
        return l2_normalise(_pooled(self.model.get_text_features(**tokens))).cpu()

    def prepare(self, features: Features) -> Features:
        return features

    def score(self, features: Features, questions: Sequence[str]) -> Scores:
        cosine = self.text_embeddings(questions) @ features["image"].float().T
        return Scores(score=cosine.numpy(), probability=self._probability(cosine))

    def _probability(self, cosine: torch.Tensor) -> np.ndarray | None:
        return None

    def embed(self, features: Features) -> np.ndarray:
        return l2_normalise(features["image"]).numpy()


class ClipRelevance(_DualEncoderRelevance):
    """Relevance model `clip:<source>` (`spec.Source`); probability = its fitted calibration of the cosine, when it
    has one (see the module docstring)."""

    model_class = "CLIPModel"
    kind = "clip"

    def __init__(self, source: str, *args, **kwargs):
        super().__init__(source, *args, **kwargs)
        folder = source if Path(source).is_dir() else None
        self.calibration = calibration_for(self.spec, folder)
        self.redundancy = calibration_for(self.spec, folder, "redundancy")
        self.has_probability = self.calibration is not None

    def describe(self) -> dict:
        description = super().describe()
        if self.calibration is not None:  # the map changes the probabilities that a score cache keeps
            description["scoring"] = {"calibration": self.calibration.key()}
        return description

    def _probability(self, cosine: torch.Tensor) -> np.ndarray | None:
        return None if self.calibration is None else self.calibration(cosine.numpy())


class SiglipRelevance(_DualEncoderRelevance):
    """Relevance model `siglip:<source>` (`spec.Source`); probability = SigLIP's sigmoid."""

    model_class = "SiglipModel"
    kind = "siglip"
    text_padding = "max_length"  # SigLIP pools the last token and was trained on max-length padded text
    has_probability = True

    def _probability(self, cosine: torch.Tensor) -> np.ndarray:
        scale = self.model.logit_scale.detach().float().exp().cpu()
        bias = self.model.logit_bias.detach().float().cpu()
        return torch.sigmoid(cosine * scale + bias).numpy()
