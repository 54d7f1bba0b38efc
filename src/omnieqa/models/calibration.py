"""Match probabilities for models whose raw score is not one: a logistic map fitted on labelled (question, view)
pairs, so that every relevance model's `probability` means what BLIP-2's does (how likely this view shows what the
question asks about) and one gamma, tau and lam serve every model.

    p = sigmoid(slope * t(score) + intercept),   slope > 0,
    t = log(max(score, floor)), the identity, or -log(max(1 - score, floor)) ("log1m", for a cosine: p -> 1 at 1)

The map is monotone increasing (ranking by probability is ranking by score) and lies in (0, 1). It is fitted with
the matching pairs weighted to BLIP-2's prior: its ITM head learnt from one matching pair per two hard negatives
(prior 1/3), so its probability answers "does this view match?" on those odds, not on the odds of one labelled
set (where one face in twenty is evidence). Without the reweighting a weak model's probabilities would all lie
below BLIP-2's gamma 0.1 just because matching faces are rare in an episode. The fitted maps
ship in `models/data/calibration.json`, keyed by model spec; `benchmarks/calibrate.py` refits them on the
labelled evidence set's `fit` questions (`benchmarks/data/evidence/`), and `benchmarks/evidence.py` prints the
reliability table of the result on the held-out questions.

A second map of the same form serves MMR: its redundancy, the probability that a candidate view shows the evidence
a chosen view shows, as a logistic map of t = -log(1 - cosine) of the two views' embeddings ("log1m"), so that a
view identical to a chosen one is fully redundant (p -> 1 as the cosine -> 1, so a near-duplicate
frame of a walk brings MMR no new evidence). It is fitted on pairs of faces of the
same labelled questions, one face showing a question's evidence, the pair matching when the other does too, at
the set's own odds (a view shares its evidence with few others). Without it lam weighs a
probability against a cosine whose spread depends on the embedding: lite's pooled features span cosines 0.17-0.75
between unrelated views, so the penalty outweighed the relevance and MMR took ceilings and other rooms. With it
both terms of MMR are probabilities. BLIP-2 keeps the paper's cosine. The maps ship in
`models/data/redundancy.json`; a checkpoint folder's `omnieqa_redundancy.json` overrides it.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import OmniEQAError

TRANSFORMS = ("log", "identity", "log1m")
#: what a map gives -> (its packaged table, its file in a checkpoint folder)
MAPS = {"match": ("data/calibration.json", "omnieqa_calibration.json"),
        "redundancy": ("data/redundancy.json", "omnieqa_redundancy.json")}


ITM_PRIOR = 1 / 3  # BLIP-2's ITM: one matching pair per two hard negatives


def prior_weights(label, prior: float | None) -> np.ndarray:
    """Per-pair weights (mean 1) under which matching pairs (label True) make up `prior` of the weight."""
    label = np.asarray(label, dtype=bool).ravel()
    if prior is None:
        return np.ones(label.size)
    if not 0.0 < prior < 1.0:
        raise CalibrationError(f"calibration prior must be in (0, 1), got {prior}")
    base = label.mean()
    return np.where(label, prior / base, (1 - prior) / (1 - base))


class CalibrationError(OmniEQAError, ValueError):
    """A calibration file or fit input that cannot be used."""


@dataclass(frozen=True)
class Calibration:
    """A fitted logistic map from a model's raw score to its match probability (see the module docstring)."""

    slope: float
    intercept: float
    transform: str = "identity"
    floor: float = 1e-6
    fitted_on: str = ""

    def __post_init__(self):
        if self.transform not in TRANSFORMS:
            raise CalibrationError(f"calibration transform must be one of {TRANSFORMS}, not {self.transform!r}")
        if not (np.isfinite(self.slope) and self.slope > 0 and np.isfinite(self.intercept)):
            raise CalibrationError(f"calibration needs a finite slope > 0 and a finite intercept, got "
                                   f"slope={self.slope}, intercept={self.intercept}")

    def _t(self, score: np.ndarray) -> np.ndarray:
        score = np.asarray(score, dtype=np.float64)
        if self.transform == "log":
            return np.log(np.maximum(score, self.floor))
        if self.transform == "log1m":
            return -np.log(np.maximum(1.0 - score, self.floor))
        return score

    def __call__(self, score) -> np.ndarray:
        """The map's probabilities (match or redundancy), float32, the shape of `score`."""
        z = self.slope * self._t(score) + self.intercept
        return (0.5 * (1.0 + np.tanh(0.5 * z))).astype(np.float32)  # sigmoid without overflow

    def key(self) -> str:
        """What identifies the map (part of a model's fingerprint)."""
        return f"{self.transform}:{self.slope!r}:{self.intercept!r}:{self.floor!r}"

    @classmethod
    def fit(cls, score, label, transform: str = "identity", floor: float = 1e-6, prior: float | None = ITM_PRIOR,
            l2: float = 1e-3, fitted_on: str = "") -> "Calibration":
        """Maximum-likelihood logistic regression of `label` (bool) on t(`score`), Newton's method with a small
        ridge `l2` on the slope; both arrays of one shape. With `prior`, matching and other pairs are weighted so
        that matching pairs make up that fraction of the total weight (None: the set's own fraction). Raises
        CalibrationError when the labels are all one class or the fit does not come out increasing."""
        label = np.asarray(label, dtype=np.float64).ravel()
        if label.size == 0 or label.min() == label.max():
            raise CalibrationError("calibration needs both matching and non-matching pairs")
        weight = prior_weights(label, prior)
        t = cls(1.0, 0.0, transform, floor)._t(score).ravel()
        mean, scale = t.mean(), t.std() or 1.0
        x = np.stack([(t - mean) / scale, np.ones_like(t)], axis=1)  # standardised: Newton converges in a few steps
        w = np.zeros(2)
        ridge = np.diag([l2 * label.size, 0.0])
        for _ in range(100):
            p = 1.0 / (1.0 + np.exp(-(x @ w)))
            grad = x.T @ (weight * (p - label)) + ridge @ w
            hess = (x * (weight * p * (1 - p))[:, None]).T @ x + ridge + 1e-9 * np.eye(2)
            step = np.linalg.solve(hess, grad)
            w -= step
            if np.abs(step).max() < 1e-10:
                break
        slope, intercept = w[0] / scale, w[1] - w[0] * mean / scale
        if not slope > 0:
            raise CalibrationError(f"the fitted map is not increasing (slope {slope:.3g}): the score does not "
                                   "rank matching views above others on this set")
        return cls(float(slope), float(intercept), transform, floor, fitted_on)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict, where: str = "calibration") -> "Calibration":
        try:
            return cls(**data)
        except TypeError as exc:
            raise CalibrationError(f"{where}: {exc}") from None


def packaged_calibrations(what: str = "match") -> dict[str, Calibration]:
    """The maps of kind `what` ("match" or "redundancy", see the module docstring) that ship with the package,
    by model spec."""
    packaged = MAPS[what][0]
    data = json.loads(resources.files("omnieqa.models").joinpath(packaged).read_text())
    return {spec: Calibration.from_json(entry, f"{packaged}[{spec!r}]") for spec, entry in data.items()}


def calibration_for(spec: str, folder: str | Path | None = None, what: str = "match") -> Calibration | None:
    """The map of kind `what` for a model: its file in the checkpoint folder (`omnieqa_calibration.json`,
    `omnieqa_redundancy.json`) when there is one, else the packaged map for its spec, else None."""
    if folder is not None and (path := Path(folder) / MAPS[what][1]).is_file():
        try:
            return Calibration.from_json(json.loads(path.read_text()), str(path))
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{path}: not JSON ({exc})") from None
    return packaged_calibrations(what).get(spec)


def write_calibration(spec: str, calibration: Calibration, path: Path) -> None:
    """Store `calibration` under `spec` in the JSON table at `path` (other entries are kept)."""
    table = json.loads(path.read_text()) if path.is_file() else {}
    table[spec] = calibration.to_json()
    from ..store import atomic_write

    atomic_write(path, (json.dumps(table, indent=2, sort_keys=True) + "\n").encode())
