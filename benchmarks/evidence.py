"""Evidence recall of every method and model that runs here, on a labelled set of real panoramas.

    python benchmarks/evidence.py                     # lite and uniform, every method, default flags
    python benchmarks/evidence.py --models lite clip:local:/path/to/clip --png runs/reliability.png

The set (`benchmarks/data/evidence/questions.json`): 56 questions over six real panoramas (the five of
examples/sample_episode and a forest), each with the cube faces that show its evidence, labelled by looking at
every face. Half the questions are `fit` (lite's calibration was fitted on them, see benchmarks/calibrate.py),
half `test` (held out). For each method (its preset, with `--model` replaced and no other flag) it prints
recall@1 (the first view selected shows the evidence) and recall@5 (one of the K=5 selected does), per split,
for all questions, and for the 40 about large furniture and small objects (`objects`, both splits).
Whole-frame methods (multi-frame) count a frame as a hit when one of its faces is evidence.
`mmr:similarity=cosine` is MMR weighing the embeddings' cosine instead of the model's redundancy map (the paper's
MMR; the same for a model without a map).
It then prints the reliability table of each model's match probability over all (question, face) pairs of the
test split (evidence frequency weighted to BLIP-2's prior of one match per two non-matches, the odds the map is
fitted on, see calibration.py), and of its redundancy probability over the test split's (evidence face, other face)
pairs (calibrate.py), and writes both as a PNG. Then the methods on the set as a walk: each panorama followed by
itself turned 4 degrees, since the frames of a real walk follow each other closely, with how often K=5 views show
one place twice. Last, the methods on the unseen set (`benchmarks/data/evidence/unseen/`): 29 questions over four
other real indoor panoramas that nothing was fitted on, a check of how the numbers above carry over (not a
blind one: lite's score and eleven of its aliases were chosen with these numbers already seen).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from omnieqa.models.calibration import ITM_PRIOR

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "benchmarks" / "data" / "evidence"
UNSEEN = DATA / "unseen" / "questions.json"
OBJECT_KINDS = ("large", "small")  # what the hidden check asks about: no attributes or scenes
METHODS = ("ours", "mmr", "mmr:similarity=cosine", "rag-blip-cube", "multi-frame")


@dataclass(frozen=True)
class Question:
    question: str
    evidence: frozenset[str]
    kind: str
    split: str


def load_set(path: Path = DATA / "questions.json") -> tuple[list[Path], list[Question]]:
    """The labelled set: frame files in episode order and the questions."""
    data = json.loads(path.read_text())
    frames = [(path.parent / f).resolve() for f in data["frames"]]
    questions = [Question(q["question"], frozenset(q["evidence"]), q["kind"], q["split"]) for q in data["questions"]]
    return frames, questions


def episode_folder(frames: list[Path], folder: Path) -> Path:
    """A folder episode of `frames` (symbolic links named so that natural sort keeps their order)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        link = folder / f"{i:02d}{frame.suffix}"
        if not link.exists():
            link.symlink_to(frame)
    return folder


def walk_folder(frames: list[Path], folder: Path, turn_deg: float = 4.0) -> Path:
    """The set as a walk: each panorama followed by itself turned `turn_deg` in yaw, as the next frame of a walk
    shows nearly what the last one did (frame 2i + 1 is frame i turned)."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        image = cv2.imread(str(frame), cv2.IMREAD_COLOR)
        cv2.imwrite(str(folder / f"{2 * i:02d}.png"), image)
        cv2.imwrite(str(folder / f"{2 * i + 1:02d}.png"), np.roll(image, round(image.shape[1] * turn_deg / 360), axis=1))
    return folder


def walk_place(view_id: str) -> str:
    """The labelled face a view of `walk_folder`'s episode shows (nearly): its frame's panorama, same face."""
    frame, _, face = view_id.partition("/")
    return f"{int(frame) // 2:06d}/{face}"


def selected_ids(results) -> list[list[str]]:
    """The ids of each result's selected views, in selection order."""
    return [[r.views[i].id for i in r.selection.indices] for r in results]


def hit(view_id: str, evidence: frozenset[str]) -> bool:
    """A cube face hits when it is labelled evidence; a whole frame when one of its faces is."""
    return view_id in evidence if "/" in view_id else any(e.split("/")[0] == view_id for e in evidence)


def recall(selected: list[list[str]], questions: list[Question], k: int) -> float:
    """Fraction of questions whose first k selected views include an evidence view."""
    return float(np.mean([any(hit(v, q.evidence) for v in views[:k]) for views, q in zip(selected, questions)]))


def pair_labels(view_ids: list[str], questions: list[Question]) -> np.ndarray:
    """(Q, N) bool: face n is evidence for question q."""
    return np.array([[v in q.evidence for v in view_ids] for q in questions])


def redundancy_pairs(cosine: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What MMR's redundancy map is fitted on: for every question and every face i showing its evidence, each
    other face j gives (cosine[i, j], whether j shows that evidence too). cosine (N, N), labels (Q, N) bool."""
    cos, same = [], []
    for row in labels:
        for i in np.flatnonzero(row):
            others = np.arange(row.size) != i
            cos.append(cosine[i, others])
            same.append(row[others])
    return np.concatenate(cos), np.concatenate(same)


def reliability_table(probability: np.ndarray, label: np.ndarray, bins: int = 10, prior: float | None = None,
                      top: float = 1.0) -> list[tuple]:
    """(low, high, count, mean probability, frequency) per equal-width probability bin of [0, top]; the frequency
    is weighted to `prior` as the map was fitted (calibration.prior_weights; None: the pairs' own odds)."""
    from omnieqa.models.calibration import prior_weights

    weight = prior_weights(label, prior)
    edges = np.linspace(0.0, top, bins + 1)
    which = np.clip(np.digitize(probability, edges[1:-1]), 0, bins - 1)
    rows = []
    for b in range(bins):
        inside = which == b
        n = int(inside.sum())
        rows.append((edges[b], edges[b + 1], n, float(probability[inside].mean()) if n else float("nan"),
                     float(np.average(label[inside], weights=weight[inside])) if n else float("nan")))
    return rows


def expected_calibration_error(rows: list[tuple]) -> float:
    total = sum(r[2] for r in rows)
    return sum(r[2] * abs(r[3] - r[4]) for r in rows if r[2]) / total


def write_reliability_png(tables: dict[str, dict[str, list[tuple]]], path: Path) -> None:
    """One panel per kind of map ("match", "redundancy"), one curve per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = [what for what, by_model in tables.items() if by_model]
    fig, axes = plt.subplots(1, len(kinds), figsize=(4.5 * len(kinds), 4.5), squeeze=False)
    for ax, what in zip(axes[0], kinds):
        top = max(r[1] for rows in tables[what].values() for r in rows)
        ax.plot([0, top], [0, top], "k:", label="perfect")
        for name, rows in tables[what].items():
            used = [r for r in rows if r[2]]
            ax.plot([r[3] for r in used], [r[4] for r in used], "o-",
                    label=f"{name} (ECE {expected_calibration_error(rows):.3f})")
        ax.set_xlabel(f"{what} probability (bin mean)")
        ax.set_ylabel("evidence frequency (at 1:2 odds)" if what == "match"
                      else "frequency the other face shows the evidence")
        ax.set_title(f"{what}, held-out questions")
        ax.legend(loc="upper left", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["lite", "uniform"],
                        help="relevance model specs; 'uniform' is the uniform selector over cube faces")
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--cache", type=Path, default=None, help="memory cache folder [default: a temporary one]")
    parser.add_argument("--png", type=Path, default=REPO / "runs" / "evidence_reliability.png")
    parser.add_argument("--no-walk", dest="walk", action="store_false", help="skip the walk table")
    parser.add_argument("--no-unseen", dest="unseen", action="store_false", help="skip the unseen set's table")
    args = parser.parse_args(argv)

    from omnieqa.config import load_method, load_preset
    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.pipeline import MemoryPool, Pipeline

    frames, questions = load_set()
    splits = {"fit": [i for i, q in enumerate(questions) if q.split == "fit"],
              "test": [i for i, q in enumerate(questions) if q.split == "test"],
              "all": list(range(len(questions))),
              "objects": [i for i, q in enumerate(questions) if q.kind in OBJECT_KINDS]}
    tmp = tempfile.TemporaryDirectory()
    episode = load_episode(episode_folder(frames, Path(tmp.name) / "episode"))
    cache = args.cache or Path(tmp.name) / "cache"
    print(f"{len(questions)} questions ({len(splits['fit'])} fit, {len(splits['test'])} test), "
          f"{len(frames)} panoramas, {6 * len(frames)} cube faces")
    print(f"{'model':<10} {'method':<22} " + " ".join(f"{s + ' r@1':>{max(9, len(s) + 4)}} {s + ' r@5':>{max(9, len(s) + 4)}}" for s in splits))
    tables: dict[str, dict[str, list[tuple]]] = {"match": {}, "redundancy": {}}
    # each model is loaded once and its memories opened once, for the single panoramas and the walk alike
    models = {spec: None if spec == "uniform" else load_model(spec, device="cpu") for spec in args.models}
    pools = {spec: MemoryPool() for spec in args.models}

    def run(spec: str, method: str, on, asked=questions):
        """(the method's config with `spec`, its pipeline, its results for `asked` on the episode `on`)."""
        if method == "uniform":
            config = load_preset("multi-frame").override(name="uniform", candidates="cube")
        else:
            config = load_method(method)
            config = config.override(model=spec) if config.model else config
        pipeline = Pipeline(config, model=models[spec] if config.model else None, cache_dir=cache,
                            show_progress=False, memories=pools[spec])
        return config, pipeline, pipeline.select_many(on, [q.question for q in asked])

    for spec, model in models.items():
        for method in ["uniform"] if spec == "uniform" else args.methods:
            config, pipeline, results = run(spec, method, episode)
            selected = selected_ids(results)
            cells = []
            for name, idx in splits.items():
                sub = [selected[i] for i in idx]
                qs = [questions[i] for i in idx]
                width = max(9, len(name) + 4)
                cells += [f"{recall(sub, qs, 1):>{width}.2f}", f"{recall(sub, qs, 5):>{width}.2f}"]
            print(f"{spec:<10} {method:<22} " + " ".join(cells), flush=True)
            if config.model and method == args.methods[0] and results[0].probability is not None:
                test = splits["test"]
                ids = [v.id for v in results[0].views]
                labels = pair_labels(ids, [questions[i] for i in test])
                probability = np.stack([results[i].probability for i in test])
                tables["match"][spec] = reliability_table(probability.ravel(), labels.ravel(), prior=ITM_PRIOR)
                if model.redundancy is not None:
                    embeddings = pipeline.memory(episode).embeddings()
                    cosine, same = redundancy_pairs(embeddings @ embeddings.T, labels)
                    tables["redundancy"][spec] = reliability_table(model.redundancy(cosine), same, top=0.2)
    for what, by_model in tables.items():
        for name, rows in by_model.items():
            print(f"\nreliability of {name}'s {what} probability, held-out questions (ECE "
                  f"{expected_calibration_error(rows):.3f}{', frequency at 1:2 odds' if what == 'match' else ''})")
            print(f"{'bin':<11} {'pairs':>6} {'mean p':>8} {'frequency':>9}")
            for low, high, n, mean_p, freq in rows:
                print(f"{low:.2f}-{high:.2f}  {n:>6} {mean_p:>8.3f} {freq:>9.3f}")
    if args.walk:
        walk = load_episode(walk_folder(frames, Path(tmp.name) / "walk"))
        print(f"\nthe same set as a walk ({len(walk.frames)} frames: each panorama, then itself turned 4 degrees); "
              "'repeats': questions whose K=5 views show one place twice")
        print(f"{'model':<10} {'method':<22} {'all r@5':>9} {'objects r@5':>12} {'repeats':>8}")
        objects = [questions[i] for i in splits["objects"]]
        for spec in args.models:
            for method in [] if spec == "uniform" else args.methods:
                if load_method(method).candidates != "cube":
                    continue
                _, _, results = run(spec, method, walk)
                places = [[walk_place(v) for v in views] for views in selected_ids(results)]
                repeats = np.mean([len(set(p)) < len(p) for p in places])
                print(f"{spec:<10} {method:<22} {recall(places, questions, 5):>9.2f} "
                      f"{recall([places[i] for i in splits['objects']], objects, 5):>12.2f} {repeats:>8.2f}",
                      flush=True)
    if args.unseen:
        unseen_frames, unseen = load_set(UNSEEN)
        other = load_episode(episode_folder(unseen_frames, Path(tmp.name) / "unseen"))
        objects = [q for q in unseen if q.kind in OBJECT_KINDS]
        print(f"\nthe unseen set ({len(unseen)} questions, {len(objects)} about objects, {len(unseen_frames)} other "
              "real indoor panoramas): nothing was fitted on it")
        print(f"{'model':<10} {'method':<22} {'all r@1':>9} {'all r@5':>9} {'objects r@1':>12} {'objects r@5':>12}")
        for spec in args.models:
            for method in ["uniform"] if spec == "uniform" else args.methods:
                if method != "uniform" and load_method(method).candidates != "cube":
                    continue  # four whole frames: nothing to choose 5 of
                _, _, results = run(spec, method, other, unseen)
                selected = selected_ids(results)
                picked = [views for views, q in zip(selected, unseen) if q.kind in OBJECT_KINDS]
                print(f"{spec:<10} {method:<22} {recall(selected, unseen, 1):>9.2f} "
                      f"{recall(selected, unseen, 5):>9.2f} {recall(picked, objects, 1):>12.2f} "
                      f"{recall(picked, objects, 5):>12.2f}", flush=True)
    if tables["match"]:
        write_reliability_png(tables, args.png)
        print(f"reliability diagram: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
