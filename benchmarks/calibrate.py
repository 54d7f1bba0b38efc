"""Fit a relevance model's match probability on the labelled evidence set (re-runnable; see calibration.py).

    python benchmarks/calibrate.py                        # lite: refit the packaged map (models/data/calibration.json)
    python benchmarks/calibrate.py --model clip:<folder>  # a CLIP checkpoint: writes <folder>/omnieqa_calibration.json

Every (question, cube face) pair of the set's `fit` questions is one example, labelled by whether the face shows
the question's evidence; the map is a logistic regression of that label on t(raw score), t = log for lite (its
score is a product of probabilities spanning decades) and the identity for CLIP's cosine. The `test` questions
are left out: benchmarks/evidence.py reports recall and reliability on them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from evidence import REPO, episode_folder, load_set, pair_labels  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="lite", help="lite or clip:<checkpoint folder>")
    args = parser.parse_args(argv)

    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.models.calibration import Calibration, write_calibration
    from omnieqa.models.spec import parse_spec
    from omnieqa.views import candidate_views, materialize

    spec = parse_spec(args.model)
    if spec.backend not in ("lite", "clip"):
        parser.error("only lite and clip are calibrated here (BLIP-2 and SigLIP have their own probability)")
    frames, questions = load_set()
    fit = [q for q in questions if q.split == "fit"]
    with tempfile.TemporaryDirectory() as tmp:
        episode = load_episode(episode_folder(frames, Path(tmp) / "episode"))
        views = candidate_views(episode)
        model = load_model(args.model, device="cpu")
        features = model.encode(materialize(episode, views, max(1, episode.size[0] // 4)))
    raw = model.score(features, [q.question for q in fit]).score
    labels = pair_labels([v.id for v in views], fit)
    transform = "log" if spec.backend == "lite" else "identity"
    calibration = Calibration.fit(raw, labels, transform=transform,
                                  fitted_on=f"benchmarks/data/evidence fit split: {len(fit)} questions x "
                                            f"{len(views)} faces, {int(labels.sum())} evidence pairs")
    print(f"{args.model}: p = sigmoid({calibration.slope:.4f} * {transform}(score) + {calibration.intercept:.4f})"
          f"  ({calibration.fitted_on})")
    if spec.backend == "lite":
        path = REPO / "src" / "omnieqa" / "models" / "data" / "calibration.json"
        write_calibration("lite", calibration, path)
    else:
        path = Path(spec.source) / "omnieqa_calibration.json"
        path.write_text(__import__("json").dumps(calibration.to_json(), indent=2) + "\n")
    print(f"written: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
