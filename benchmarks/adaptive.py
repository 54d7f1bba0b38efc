"""Do the views follow the question? Six fixed faces against ring:8 and refinement, on evidence that straddles seams.

    python benchmarks/adaptive.py                       # lite and the tiny BLIP-2, 3 seam episodes, all four parts
    python benchmarks/adaptive.py --models lite --episodes 5 --keep runs/seam_episodes

1. Whole objects: seam-room episodes (`omnieqa.render.seams`, rendered with the project's own renderer): real
   object crops from the sample panoramas (a bed, a sofa, a bathtub, ...) placed across cube-face seams at known
   directions, one question per object ("Where is the bed in the blue room?"). Each episode has two rooms of four
   objects, eight kinds, so every object is the only one of its kind in its episode (as OpenEQA's questions are
   mostly about one object; with repeated kinds the question would hinge on the room's colour, which no
   offline model reads). Metric: the share of questions for
   which some selected view of the object's frame contains the whole object (its four corners, so the whole
   quad: `SeamQuestion.seen_whole_by`); and how much of it the best selected view shows (mean visible share).
2. Evidence recall on the labelled real panoramas of `benchmarks/evidence.py` (56 questions, six panoramas):
   a view hits when it shows at least half of an evidence face (the labels are per face; a face is all of
   itself), recall@1 and @5.
3. Cost per question, same model, same episode, warm memory (built, and for refinement its probed views already
   encoded by an earlier pass over the same questions): scoring + selection + refinement, median over the seam
   questions (the best of three passes, each measuring every method in turn), `ours-refine` (and ring:8) against
   `ours`, on an episode of OpenEQA's size (170 frames: the seam rooms over and over, so the content-addressed
   memory encodes only the distinct ones; 1020 cube faces to score) and on a seam episode itself (two frames,
   where the ~105 views refinement probes outnumber the 12 candidates).
   Beside it, a user's first question: `omnieqa select` in a fresh process on the ingested episode, its view
   store removed (so refinement encodes every view it probes), wall seconds against `ours`' own first question,
   on both episodes, the best of `--first-passes` (each measuring every method in turn). What a first use of the
   cache does once, whatever the question (hashing the models' weights, exporting lite's ONNX model), is done
   by one unmeasured `select` before them and printed apart: it fell on whichever method came first.
4. Real panoramas cut at their seams (`benchmarks/real_seams.py`): hit and whole of the objects of the labelled
   and unseen rooms, on the panoramas as recorded and turned 45 degrees, per split (fit, test, unseen).

Methods: `ours` (cube, the paper's), `ours:candidates=ring:8`, `ours-refine` (cube then refined), each with the
model replaced and no other flag. The tiny BLIP-2 is randomly initialised: its rows show the mechanics and the
cost, not quality.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import evidence  # noqa: E402  (the labelled set and its recall)
import real_seams  # noqa: E402  (hit and whole on real panoramas)

METHODS = {"cube": "ours", "ring:8": "ours:candidates=ring:8", "refine": "ours-refine"}


def faces_shown(view) -> list[str]:
    """The cube face ids ("000003/right") of which a view shows at least half (the labels are per face); a whole
    frame is its own id."""
    from omnieqa.projection import FACE_ANGLES, FACES, visible_fraction
    from omnieqa.projection.geometry import camera_rotation

    if view.face is None or view.face in FACES:
        return [view.id]
    square = np.array([[-1, 1, 1], [1, 1, 1], [1, -1, 1], [-1, -1, 1]], np.float64)
    return [f"{view.frame:06d}/{f}" for f in FACES
            if visible_fraction(square @ camera_rotation(*FACE_ANGLES[f]).T, *view.spec.angles) >= 0.5 - 1e-6]


def evidence_recall(results, questions, k: int) -> float:
    """Share of questions whose first k selected views show at least half of an evidence face."""
    return float(np.mean([any(e in q.evidence for v in r.selected[:k] for e in faces_shown(v))
                          for r, q in zip(results, questions)]))


def whole_object(results, questions) -> tuple[float, float]:
    """(share of questions with a selected view of the object's frame containing it whole, mean over questions
    of the largest visible share of the object in one selected view)."""
    whole, shown = [], []
    for result, q in zip(results, questions):
        views = [(v.frame, *v.spec.angles) for v in result.selected if v.face is not None]
        whole.append(q.seen_whole_by(views))
        shown.append(max([q.seen_fraction(*v[1:]) for v in views if v[0] == q.frame], default=0.0))
    return float(np.mean(whole)), float(np.mean(shown))


def pipelines(spec: str, model, cache: Path, methods: dict = METHODS) -> dict:
    """{name: pipeline of `methods`' method (a spec or a MethodConfig) with the model replaced}, sharing one pool
    of open memories."""
    from omnieqa.config import load_method
    from omnieqa.pipeline import MemoryPool, Pipeline

    pool = MemoryPool(4)
    out = {}
    for name, method in methods.items():
        config = (load_method(method) if isinstance(method, str) else method).override(model=spec, name=name)
        out[name] = Pipeline(config, model=model, cache_dir=cache, show_progress=False, memories=pool)
    return out


def per_question_seconds(pipeline, episode, questions) -> float:
    """Median over questions of the question-dependent seconds (scoring, selection, refinement), one at a time."""
    times = []
    for q in questions:
        result = pipeline.select(episode, q)
        times.append(sum(result.seconds.get(k, 0.0) for k in ("scoring", "selection", "refinement")))
    return statistics.median(times)


def warm_seconds(spec: str, device: str, cache: Path, episodes: dict, questions, passes: int = 3) -> dict:
    """{(method, episode name): `per_question_seconds`} with a freshly loaded model each time over a warm memory
    (the memory and the views earlier passes probed are on disk, but no question has been seen by this model:
    lite keeps a question's labels); the best of `passes`. Each pass measures every method in turn, so that the
    load of the shared machine weighs on all of them alike."""
    from omnieqa.models import load_model

    best: dict = {}
    for _ in range(passes):
        for where, episode in episodes.items():
            for name in METHODS:
                pipeline = pipelines(spec, load_model(spec, device=device), cache)[name]
                seconds = per_question_seconds(pipeline, episode, questions)
                best[name, where] = min(seconds, best.get((name, where), float("inf")))
    return best


def long_episode(episodes, folder: Path, n: int = 170):
    """An n-frame episode cycling through the frames of `episodes` (symbolic links named in time order)."""
    from omnieqa.episode import load_episode

    frames = [f.path for e in episodes for f in e.frames]
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        frame = frames[i % len(frames)]
        link = folder / f"{i:05d}{frame.suffix}"
        if not link.exists():
            link.symlink_to(frame.resolve())
    return load_episode(folder)


def model_spec(spec: str, root: Path) -> tuple[str, str]:
    """(the spec to load, its label): `tiny-blip2` becomes a randomly initialised BLIP-2 written under root."""
    if spec != "tiny-blip2":
        return spec, spec
    from omnieqa.testing import make_tiny_blip2

    return f"blip2:local:{make_tiny_blip2(root / 'tiny_blip2')}", "tiny BLIP-2"


def first_question_seconds(spec: str, method: str, episode, question: str, cache: Path, memory_root: Path,
                           device: str) -> tuple[float, float]:
    """(wall seconds of `omnieqa select` in a fresh process, the question's own seconds it reports: scoring,
    selection, refinement) with the episode's memory on disk and its view store removed (cold), as a user's first
    question after `omnieqa ingest`."""
    import json
    import shutil
    import subprocess
    import time

    shutil.rmtree(memory_root / "views", ignore_errors=True)
    command = [sys.executable, "-m", "omnieqa.cli", "select", str(episode.root), question, "--method", method,
               "--model", spec, "--cache", str(cache), "--device", device, "--no-ingest", "--json", "-q"]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    seconds = json.loads(done.stdout)["seconds"]
    return wall, sum(seconds.get(k, 0.0) for k in ("scoring", "selection", "refinement"))


def first_questions(spec: str, runs: dict, episodes: dict, question: str, cache: Path, device: str,
                    passes: int) -> tuple[dict, float]:
    """({(method, episode name): `first_question_seconds`, the best wall of `passes`}, wall seconds of the one
    unmeasured `select` before them that does the cache's one-time work: refinement on the last episode, so that
    every model it needs is loaded and exported once)."""
    last = list(episodes.values())[-1]
    setup = first_question_seconds(spec, METHODS["refine"], last, question, cache, runs["refine"].memory(last).root,
                                   device)[0]
    best: dict = {}
    for _ in range(passes):
        for where, episode in episodes.items():
            for name in runs:
                got = first_question_seconds(spec, METHODS[name], episode, question, cache,
                                             runs[name].memory(episode).root, device)
                best[name, where] = min(got, best.get((name, where), (float("inf"),)))
    return best, setup


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["lite", "tiny-blip2"],
                        help="relevance model specs; tiny-blip2 is a randomly initialised BLIP-2 made here")
    parser.add_argument("--episodes", type=int, default=3, help="seam episodes (two rooms of four objects each)")
    parser.add_argument("--width", type=int, default=1024, help="seam frames' width in px")
    parser.add_argument("--device", default="cpu", help="where the models run (cuda for a real BLIP-2)")
    parser.add_argument("--keep", type=Path, default=None, help="render the seam episodes here and keep them")
    parser.add_argument("--first-passes", type=int, default=2, help="first questions measured per method and "
                        "episode, the best kept (each a fresh process)")
    parser.add_argument("--no-real", dest="real", action="store_false", help="skip part 4 (benchmarks/real_seams.py "
                        "prints it alone)")
    args = parser.parse_args(argv)

    from transformers.utils import logging as hf_logging

    from omnieqa.episode import load_episode
    from omnieqa.models import load_model
    from omnieqa.render.seams import seam_episode
    hf_logging.disable_progress_bar()  # one bar per model load, and the warm passes load many
    warnings.filterwarnings("ignore", message="method .* fine-tuned BLIP-2")  # the tiny BLIP-2 has no adapter

    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    seam_root = args.keep or root / "seams"
    seam_sets = []
    for seed in range(args.episodes):
        questions = seam_episode(seam_root / f"seed{seed}", n_frames=2, seed=seed, width=args.width)
        seam_sets.append((load_episode(seam_root / f"seed{seed}"), questions))
    n_questions = sum(len(qs) for _, qs in seam_sets)
    frames, labelled = evidence.load_set()
    real = load_episode(evidence.episode_folder(frames, root / "evidence"))
    seams, seam_questions = seam_sets[0]
    print(f"seam rooms: {args.episodes} episodes of 2 frames of {seams.size[0]}x{seams.size[1]}, {n_questions} objects "
          f"across seams; evidence set: {len(labelled)} questions over {len(real)} panoramas; K=5")
    long = long_episode([e for e, _ in seam_sets], root / "long")
    header = (f"{'model':<11} {'method':<8} {'whole':>6} {'shown':>6} {'r@1':>5} {'r@5':>5} "
              f"{'s/q 170fr':>10} {'x ours':>7} {'s/q seam':>9} {'x ours':>7} "
              f"{'1st 170fr':>10} {'x ours':>7} {'1st seam':>9} {'x ours':>7}")
    print(header)
    loaded = {}
    for spec in args.models:
        spec, label = model_spec(spec, root)
        model = load_model(spec, device=args.device)
        cache = root / f"cache-{label.replace(' ', '_')}"
        runs = pipelines(spec, model, cache)
        loaded[label] = pipelines(spec, model, cache, real_seams.methods())
        texts = [q.question for q in seam_questions]
        episodes = {"long": long, "seam": seams}
        for name, pipeline in runs.items():
            for episode in episodes.values():
                per_question_seconds(pipeline, episode, texts)  # this episode's memory and probes, on disk
        cost = warm_seconds(spec, args.device, cache, episodes, texts)
        first, setup = first_questions(spec, runs, episodes, texts[0], cache, args.device, args.first_passes)
        for name, pipeline in runs.items():
            results = [r for ep, qs in seam_sets for r in pipeline.select_many(ep, [q.question for q in qs])]
            whole, shown = whole_object(results, [q for _, qs in seam_sets for q in qs])
            picked = pipeline.select_many(real, [q.question for q in labelled])
            cells = [f"{cost[name, w]:>{width}.4f} {cost[name, w] / cost['cube', w]:>7.2f}"
                     for w, width in (("long", 10), ("seam", 9))]
            cells += [f"{first[name, w][0]:>{width}.2f} {first[name, w][0] / first['cube', w][0]:>7.2f}"
                      for w, width in (("long", 10), ("seam", 9))]
            print(f"{label:<11} {name:<8} {whole:>6.2f} {shown:>6.2f} {evidence_recall(picked, labelled, 1):>5.2f} "
                  f"{evidence_recall(picked, labelled, 5):>5.2f} " + " ".join(cells), flush=True)
        for name in runs:
            print(f"{'':<11} {name:<8} first question's own seconds (scoring + selection + refinement, cold view "
                  f"store): 170 frames {first[name, 'long'][1]:.3f}, seam {first[name, 'seam'][1]:.3f}")
        print(f"{'':<11} the cache's one-time work (weights hashed, lite's ONNX export; one unmeasured select "
              f"before the first questions): {setup:.2f} s")
    print("whole: share of questions with a selected view holding the whole object; shown: mean largest share of "
          "the object in one view;\nr@1/r@5: evidence recall on the labelled real panoramas; s/q: seconds per "
          "question, warm memory and view store, median (scoring + selection + refinement), on the 170-frame "
          "episode and on the seam episode;\n1st: wall seconds of a user's first question, `omnieqa select` in a "
          "fresh process on the ingested episode with its view store removed, the best of --first-passes")
    if not args.real:
        return 0
    print(f"\nreal panoramas cut at their seams (benchmarks/real_seams.py): {real_seams.__doc__.split(chr(10) * 2)[2]}")
    print(real_seams.HEADER)
    sets = real_seams.episodes(root / "real")
    for label, runs in loaded.items():
        real_seams.table(label, runs, sets)
    return 0


if __name__ == "__main__":
    sys.exit(main())
