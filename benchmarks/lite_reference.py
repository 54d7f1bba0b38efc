"""Make lite's reference class distribution (re-runnable; see models/lite.py).

    python benchmarks/lite_reference.py

Averages lite's ImageNet class distribution p(c | view) over every cube face (a quarter of the frame width, as
ingest makes them) of the real indoor panoramas in `src/omnieqa/models/data/lite_reference/` (provenance in
SOURCES.md there; none is in the evidence set or the sample episode) and writes it to
`src/omnieqa/models/data/lite_reference.json`. lite's score is the lift of a view's label match over this
typical indoor view's. Run it again after changing anything lite's image side computes (weights, input size,
preprocessing, precision), then refit the calibration (benchmarks/calibrate.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from omnieqa.models.lite_vision import reference_folder

REPO = Path(__file__).resolve().parent.parent
IMAGES = reference_folder()  # the same panoramas the int8 model is calibrated on
OUT = REPO / "src" / "omnieqa" / "models" / "data" / "lite_reference.json"


def reference_distribution(model, folder: Path) -> tuple[np.ndarray, int]:
    """(1000,) mean of model.encode's class probabilities over the cube faces of the panoramas in `folder` (an
    episode folder, projected as ingest projects it), and the number of faces."""
    from omnieqa.episode import load_episode
    from omnieqa.views import auto_face_size, candidate_views, materialize

    episode = load_episode(folder)
    views = candidate_views(episode)
    faces = materialize(episode, views, auto_face_size(episode))
    return model.encode(faces)["probs"].double().mean(0).numpy(), len(views)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)

    from omnieqa.models.lite import LiteRelevance

    model = LiteRelevance(device="cpu", calibration=None)
    prior, faces = reference_distribution(model, IMAGES)
    data = {"input_size": model.input_size, "faces": faces,
            "precision": model.precision,
            "source": "models/data/lite_reference: " + ", ".join(p.name for p in sorted(IMAGES.glob("*.jpg"))),
            "prior": [float(f"{x:.6e}") for x in np.maximum(prior, 1e-12)]}
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    top = np.argsort(-prior)[:5]
    from omnieqa.models.lite import imagenet_classes

    names = imagenet_classes()
    print(f"{data['faces']} faces; most likely classes: " + ", ".join(f"{names[i]} {prior[i]:.3f}" for i in top))
    print(f"written: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
