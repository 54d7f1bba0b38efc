"""`caption:<answerer spec>`: the R-EQA-style relevance of the paper's supplementary.

Every candidate is captioned by an answerer ("Describe this image in detail."); captions and the question are
embedded with all-MiniLM-L6-v2; relevance is their cosine similarity (Top-K in the `reqa-style` preset). Captions
do not depend on the question, so they are features of the episodic memory: computed once per view and stored
(as UTF-8 bytes beside their embeddings), then every question costs one sentence embedding.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ..models.base import Features, Scores, l2_normalise
from ..models.minilm import MiniLM
from ..store import HashLedger
from .base import spec_for_keys

CAPTION_PROMPT = "Describe this image in detail."
FEATURE_FORMAT = 1  # the version of what `encode` returns; bump it when that changes, so old memories rebuild
# What makes one answerer's captions differ from another's, where it has them.
_ANSWERER_FIELDS = ("spec", "base_url", "model", "temperature", "seed", "fingerprint", "dtype", "device")


def answerer_description(answerer) -> dict:
    """{field: value} of the answerer's `_ANSWERER_FIELDS` (a blind answerer's inner one under "inner")."""
    out = {}
    for name in _ANSWERER_FIELDS:
        value = spec_for_keys(answerer) if name == "spec" else getattr(answerer, name, None)
        if isinstance(value, torch.device):
            value = value.type
        elif isinstance(value, torch.dtype):
            value = str(value).removeprefix("torch.")
        if value is None or isinstance(value, (str, int, float, bool)):
            out[name] = value
    if hasattr(answerer, "inner"):
        out["inner"] = answerer_description(answerer.inner)
    return out


def minilm_identity(minilm: MiniLM) -> dict[str, str]:
    """{file name: content hash} of the packaged sentence embedder."""
    return dict(zip((str(p.relative_to(minilm.path)) for p in minilm.files), HashLedger().hashes(minilm.files)))


def captions_to_tensor(captions: Sequence[str]) -> torch.Tensor:
    """(N, L) uint8: each caption's UTF-8 bytes, zero-padded (safetensors stores tensors only)."""
    encoded = [c.encode("utf-8") for c in captions]
    out = torch.zeros(len(encoded), max(1, max(len(b) for b in encoded)), dtype=torch.uint8)
    for i, b in enumerate(encoded):
        if b:
            out[i, :len(b)] = torch.frombuffer(bytearray(b), dtype=torch.uint8)
    return out


def tensor_to_captions(t: torch.Tensor) -> list[str]:
    return [bytes(row.tolist()).rstrip(b"\0").decode("utf-8") for row in t]


class CaptionRelevance:
    """Relevance model `caption:<answerer spec>` (see the module docstring)."""

    feature_keys = ("caption_embedding", "caption_utf8")
    state_keys: tuple[str, ...] = ()
    embedding_key = "caption_embedding"
    has_probability = False
    redundancy = None

    def __init__(self, answerer: str, device=None, **answerer_kwargs):
        from .spec import load_answerer

        self.answerer = load_answerer(answerer, device=device, **answerer_kwargs)
        self.spec = f"caption:{answerer}"
        self.minilm = MiniLM("cpu")
        self._embedder = minilm_identity(self.minilm)

    def describe(self) -> dict:
        """The captioner (spec, endpoint, model, sampling, weights, dtype and device: whatever it has of these),
        the prompt and the sentence embedder."""
        return {"kind": "caption", "answerer": answerer_description(self.answerer), "prompt": CAPTION_PROMPT,
                "embedder": self._embedder, "dtype": "float32", "device": "cpu",
                "feature_format": FEATURE_FORMAT}

    def caption(self, view: np.ndarray) -> str:
        return self.answerer.complete([view, CAPTION_PROMPT]).text

    def encode(self, views: Sequence[np.ndarray]) -> Features:
        captions = [self.caption(v) for v in views]
        return {"caption_embedding": self.minilm.embed(captions), "caption_utf8": captions_to_tensor(captions)}

    def captions(self, features: Features) -> list[str]:
        return tensor_to_captions(features["caption_utf8"])

    def prepare(self, features: Features) -> Features:
        return features

    def score(self, features: Features, questions: Sequence[str]) -> Scores:
        cosine = self.minilm.embed(questions) @ features["caption_embedding"].float().T
        return Scores(score=cosine.numpy(), probability=None)

    def embed(self, features: Features) -> np.ndarray:
        return l2_normalise(features["caption_embedding"]).numpy()
