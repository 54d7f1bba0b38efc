"""The relevance-model protocol, split at the line the whole design rests on.

- `encode(views)`: everything that does not depend on the question (preprocessing, the vision encoder, the view
  embedding), batched, on the model's device. Returns `Features`: named CPU tensors whose first dimension is the
  view, so an episode's features can be stored per frame and concatenated again.
- `score(features, questions)`: the question-dependent part, batched over all candidates and questions.
- `embed(features)`: L2-normalised view embeddings for the diversity constraint; `redundancy`, a map of their
  cosine to the probability that one view shows what another shows (MMR's penalty), or None (the cosine itself).

`state_keys` names the heavy features that `score` needs but that can be recomputed from the views (BLIP-2's
vision states); a memory with a disk budget keeps only `embedding_key` and re-encodes on demand.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, Sequence, runtime_checkable

import numpy as np
import torch

from ..checks import check_device
from ..errors import ParameterError

if TYPE_CHECKING:
    from .calibration import Calibration

Features = dict[str, torch.Tensor]


@dataclass(frozen=True)
class Scores:
    """Relevance of N views to Q questions: `score` (Q, N), the raw score (BLIP-2: l_match - l_mismatch; CLIP and
    SigLIP: cosine similarity; lite: the geometric lift of the question's labels in the view over a typical view, 1
    for a typical view), and `probability` (Q, N), the match probability in [0, 1] with BLIP-2's meaning: how likely
    this view shows what the question asks about, at the odds of BLIP-2's ITM training (one match per two
    non-matches). BLIP-2 and SigLIP compute their own; lite and CLIP map their score through a fitted calibration
    (`calibration.py`). None only for a CLIP checkpoint with no fitted map, where thresholds apply to `score`."""

    score: np.ndarray
    probability: np.ndarray | None

    def relevance(self, on: str = "probability") -> np.ndarray:
        """The values a threshold such as gamma applies to: the probability when the model has one, or `score`."""
        if on == "probability" and self.probability is not None:
            return self.probability
        if on not in ("probability", "score"):
            raise ParameterError(f"threshold_on {on!r}: relevance is thresholded on 'probability' or 'score'")
        return self.score

    def __getitem__(self, q: int) -> "Scores":
        """The scores of question q as a (1, N) Scores."""
        return Scores(self.score[q:q + 1], None if self.probability is None else self.probability[q:q + 1])

    def split(self) -> list["Scores"]:
        """One (1, N) Scores per question."""
        return [self[q] for q in range(self.score.shape[0])]

    @staticmethod
    def stack(rows: Sequence["Scores"]) -> "Scores":
        """(Q, N) Scores from (1, N) rows."""
        probability = None if rows[0].probability is None else np.concatenate([r.probability for r in rows])
        return Scores(np.concatenate([r.score for r in rows]), probability)


@runtime_checkable
class RelevanceModel(Protocol):
    spec: str
    feature_keys: tuple[str, ...]  # what encode returns
    state_keys: tuple[str, ...]    # the heavy, recomputable part of it
    embedding_key: str
    has_probability: bool
    redundancy: Calibration | None  # see the module docstring

    def describe(self) -> dict:
        """The one canonical, JSON-able description of what produces this model's features and scores, from which
        every cache key derives (`description_key`): "kind", "weights" (content hashes or hub commit, adapter
        included), "dtype" and "device" (the type: cpu, cuda) the features are encoded with, "feature_format" (the
        code's version of what `encode` returns), any setting of the model that changes features, and under
        "scoring" what changes only `score` (it keys stored scores, not the memory)."""

    def encode(self, views: Sequence[np.ndarray]) -> Features:
        """Question-independent features of uint8 (H, W, 3) RGB views."""

    def prepare(self, features: Features) -> Features:
        """Features placed for repeated scoring (e.g. on the GPU)."""

    def score(self, features: Features, questions: Sequence[str]) -> Scores:
        """(Q, N) relevance of every view to every question."""

    def embed(self, features: Features) -> np.ndarray:
        """(N, D) float32 L2-normalised view embeddings."""


def description_key(description: dict) -> str:
    """16 hex digits of the sha256 of a description's canonical JSON (sorted keys): equal descriptions, equal key."""
    return hashlib.sha256(json.dumps(description, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def concat_features(parts: Sequence[Features]) -> Features:
    """Concatenate per-chunk features along the view dimension."""
    if not parts:
        raise ValueError("no features to concatenate")
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def l2_normalise(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x.float(), dim=-1)


def batches(n: int, size: int):
    """Slices covering range(n) in chunks of `size`."""
    for start in range(0, n, size):
        yield slice(start, min(n, start + size))


def pick_device(device: str | torch.device | None) -> torch.device:
    """The requested device (checked to exist: ParameterError if not), or CUDA when available, else CPU."""
    return check_device(device)
