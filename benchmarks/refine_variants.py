"""Which refinement policy? Variants of `RefineConfig` on seam rooms kept apart from `benchmarks/adaptive.py`'s table.

    python benchmarks/refine_variants.py                          # the default and the earlier policies, seeds 3-8
    python benchmarks/refine_variants.py --variant '{"merge_deg": null}' --variant '{"fov_range": [75, 75]}'
    python benchmarks/refine_variants.py --locate 60 90 120       # where lite's probability peaks near each object

adaptive.py's table uses the seam episodes of seeds 0-2; this one, by default, seeds 3-8 (48 questions), so that a
policy is chosen on rooms the table does not show. For each variant (JSON fields over the default `RefineConfig`,
the rest of `ours-refine` with lite as it is) it prints the whole-object share, the mean visible share, the share
of questions where a chosen view (before refinement) overlaps the object at all, the views probed per question
and evidence recall r@1/r@5 on the labelled panoramas' fit and test halves (choose on fit; test is held out).

--locate: per question, lite's probability of views of each fov on a 15-degree grid within 60 (yaw) and 45
(pitch) degrees of the object's centre; prints the share of questions whose most probable grid view, framed at
120 degrees where it looks, holds the whole object: how well a view of that fov says where the evidence is.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import adaptive  # noqa: E402  (whole_object, evidence_recall)
import evidence  # noqa: E402  (the labelled set)

DEFAULT_VARIANTS = ("{}", '{"merge_deg": null}',
                    '{"steps": [30, 15, 7.5], "fov_range": [90, 120], "merge_deg": null}',
                    '{"steps": [30, 15, 7.5], "fov_range": [90, 120], "merge_deg": null, "frame_fov": null}')


def locate(sets, model, fovs) -> None:
    from omnieqa.images import read_image
    from omnieqa.projection import equirect_to_perspective

    offsets = [(dy, dp) for dp in np.arange(-45, 46, 15.0) for dy in np.arange(-60, 61, 15.0)]
    held = {fov: [] for fov in fovs}
    for episode, questions in sets:
        frames = {f.index: read_image(f.path) for f in episode.frames}
        for q in questions:
            grid = [(q.yaw_deg + dy, float(np.clip(q.pitch_deg + dp, -90, 90))) for dy, dp in offsets]
            for fov in fovs:
                pixels = [equirect_to_perspective(frames[q.frame], y, p, fov, 224) for y, p in grid]
                best = int(np.argmax(model.score(model.encode(pixels), [q.question]).probability[0]))
                held[fov].append(q.contained_by(*grid[best], 120.0))
    for fov in fovs:
        print(f"fov {fov:>5g}: most probable grid view, framed at 120 degrees, holds the object whole for "
              f"{np.mean(held[fov]):.2f} of {len(held[fov])} questions")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(3, 9)), help="seam episodes' seeds")
    parser.add_argument("--variant", action="append", default=None,
                        help="JSON object of RefineConfig fields over the default (repeatable)")
    parser.add_argument("--locate", type=float, nargs="+", default=None, help="fovs for the localisation grid")
    parser.add_argument("--keep", type=Path, default=None, help="render the seam episodes here and keep them")
    parser.add_argument("--cache", type=Path, default=None, help="memory cache folder [default: a temporary one]")
    args = parser.parse_args(argv)

    from omnieqa.config import RefineConfig, load_preset
    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.pipeline import MemoryPool, Pipeline
    from omnieqa.render.seams import seam_episode

    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    seams = args.keep or root / "seams"
    sets = [(load_episode(seams / f"seed{s}"), questions) for s in args.seeds
            for questions in [seam_episode(seams / f"seed{s}", n_frames=2, seed=s)]]
    model = load_model("lite")
    if args.locate:
        locate(sets, model, args.locate)
        return 0
    frames, labelled = evidence.load_set()
    real = load_episode(evidence.episode_folder(frames, root / "evidence"))
    splits = {s: [i for i, q in enumerate(labelled) if q.split == s] for s in ("fit", "test")}
    questions = [q for _, qs in sets for q in qs]
    pool = MemoryPool(len(sets) + 1)
    print(f"{len(questions)} seam questions (seeds {args.seeds}), {len(labelled)} labelled; lite, K=5")
    print(f"{'whole':>6} {'shown':>6} {'overlap':>8} {'probed':>7} {'fit r@1':>8} {'r@5':>5} {'test r@1':>9} "
          f"{'r@5':>5}  variant")
    for variant in args.variant or DEFAULT_VARIANTS:
        refine = RefineConfig(**{**RefineConfig().model_dump(), **json.loads(variant)})
        config = load_preset("ours-refine").override(model="lite").model_copy(update={"refine": refine})
        pipeline = Pipeline(config, model=model, cache_dir=args.cache or root / "cache", show_progress=False,
                            memories=pool)
        results = [r for episode, qs in sets for r in pipeline.select_many(episode, [q.question for q in qs])]
        whole, shown = adaptive.whole_object(results, questions)
        overlap = np.mean([any(v.frame == q.frame and q.seen_fraction(*v.spec.angles) > 0 for v in r.chosen)
                           for r, q in zip(results, questions)])
        probed = np.mean([r.refined.probed for r in results])
        picked = pipeline.select_many(real, [q.question for q in labelled])
        recall = [adaptive.evidence_recall([picked[i] for i in idx], [labelled[i] for i in idx], k)
                  for idx in splits.values() for k in (1, 5)]
        print(f"{whole:>6.2f} {shown:>6.2f} {overlap:>8.2f} {probed:>7.0f} {recall[0]:>8.2f} {recall[1]:>5.2f} "
              f"{recall[2]:>9.2f} {recall[3]:>5.2f}  {variant}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
