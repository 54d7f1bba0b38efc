"""Fit a relevance model's match probability and MMR's redundancy on the labelled evidence set (re-runnable; see
calibration.py).

    python benchmarks/calibrate.py                         # lite: refit the packaged maps
                                                           # (models/data/calibration.json, models/data/redundancy.json)
    python benchmarks/calibrate.py --model clip:local:<dir>  # a CLIP checkpoint: writes <dir>/omnieqa_calibration.json
                                                           # and <dir>/omnieqa_redundancy.json

Match: every (question, cube face) pair of the set's `fit` questions is one example, labelled by whether the face
shows the question's evidence; the map is a logistic regression of that label on t(raw score), t = log for lite (its
score is a product of probabilities spanning decades) and the identity for CLIP's cosine, at BLIP-2's ITM odds.
Redundancy: for each `fit` question, each face showing its evidence and each other face is one example, labelled by
whether the other face shows it too; the map is a logistic regression of that label on -log(1 - cosine) of the two
faces' embeddings, at the pairs' own odds. The `test` questions are left out: benchmarks/evidence.py reports recall and
reliability on them.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from evidence import REPO, episode_folder, load_set, pair_labels, redundancy_pairs  # noqa: E402


def fit_maps(model, transform: str):
    """(match map, redundancy map) of `model` (a loaded lite or CLIP), fitted on the evidence set's fit split;
    `transform` is the match map's ("log" for lite, "identity" for CLIP's cosine)."""
    from omnieqa.episode import load_episode
    from omnieqa.models.calibration import Calibration
    from omnieqa.views import candidate_views, materialize

    frames, questions = load_set()
    fit = [q for q in questions if q.split == "fit"]
    with tempfile.TemporaryDirectory() as tmp:
        episode = load_episode(episode_folder(frames, Path(tmp) / "episode"))
        views = candidate_views(episode)
        features = model.encode(materialize(episode, views, max(1, episode.size[0] // 4)))
    raw = model.score(features, [q.question for q in fit]).score
    labels = pair_labels([v.id for v in views], fit)
    match = Calibration.fit(raw, labels, transform=transform,
                            fitted_on=f"benchmarks/data/evidence fit split: {len(fit)} questions x "
                                      f"{len(views)} faces, {int(labels.sum())} evidence pairs")
    embeddings = model.embed(features)
    cosine, same = redundancy_pairs(embeddings @ embeddings.T, labels)
    redundancy = Calibration.fit(cosine, same, transform="log1m", prior=None,
                                 fitted_on=f"benchmarks/data/evidence fit split: {len(cosine)} (evidence face, "
                                           f"other face) pairs, {int(same.sum())} sharing the evidence")
    return match, redundancy


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="lite", help="lite or clip:local:<checkpoint folder>")
    args = parser.parse_args(argv)

    from omnieqa.models import load_model
    from omnieqa.models.calibration import MAPS, write_calibration
    from omnieqa.models.spec import parse_spec

    spec = parse_spec(args.model)
    if spec.name not in ("lite", "clip"):
        parser.error("only lite and clip are calibrated here (BLIP-2 and SigLIP have their own probability)")
    if spec.name == "clip" and spec.source.where != "local":
        parser.error("the maps are written into the checkpoint's folder: give clip:local:<folder>")
    transform = "log" if spec.name == "lite" else "identity"
    match, redundancy = fit_maps(load_model(args.model, device="cpu"), transform)
    print(f"{args.model}: p = sigmoid({match.slope:.4f} * {transform}(score) + {match.intercept:.4f})"
          f"  ({match.fitted_on})")
    print(f"{args.model}: redundancy = sigmoid({redundancy.slope:.4f} * -log(1 - cosine) + "
          f"{redundancy.intercept:.4f})  ({redundancy.fitted_on})")
    for what, fitted in (("match", match), ("redundancy", redundancy)):
        packaged, in_folder = MAPS[what]
        if spec.name == "lite":
            path = REPO / "src" / "omnieqa" / "models" / packaged
            write_calibration("lite", fitted, path)
        else:
            path = Path(spec.source.location) / in_folder
            path.write_text(json.dumps(fitted.to_json(), indent=2) + "\n")
        print(f"written: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
