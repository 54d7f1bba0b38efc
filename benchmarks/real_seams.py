"""Does refinement keep what the cube found? Hit and whole on real panoramas, as recorded and turned 45 degrees.

    python benchmarks/real_seams.py                      # lite and the tiny BLIP-2 (what benchmarks/adaptive.py runs)
    python benchmarks/real_seams.py --models lite

The questions of the labelled sets (`benchmarks/evidence.py`: the labelled rooms, split fit / test, and the
unseen rooms) whose evidence is exactly one horizontal cube face. The object is taken as the cone of radius r
(15, 20 and 25 degrees) around that face's centre. Each set is asked twice: on its panoramas as recorded, and on
the same panoramas turned 45 degrees in yaw (columns rolled by W/8, so that every face centre, and so every
object, lies on a seam between two faces). hit: some selected view of the object's frame contains its centre
direction; whole: one contains its whole cone. Methods: `ours` (cube), `ours:candidates=ring:8`, `ours-refine`,
each with the model replaced and no other flag, K=5, and `free`: `ours-refine` without `keep_deg` (its search
free to move away from what the cube chose, as it was before).

The fit split is what choices were made on; the test split and the unseen rooms are reported apart and were not
looked at for any choice of refinement.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import evidence  # noqa: E402  (the labelled sets)

HORIZONTAL = ("front", "right", "back", "left")
RADII = (15.0, 20.0, 25.0)
TURN_DEG = 45.0


def methods() -> dict:
    """The methods of the table: adaptive.py's three, and `free`, refinement as it was before it kept the chosen
    views' regions (`keep_deg` None), to show what keeping them costs or gains."""
    from adaptive import METHODS
    from omnieqa.config import load_preset

    free = load_preset("ours-refine")
    return {**METHODS, "free": free.override(refine=free.refine.model_copy(update={"keep_deg": None}))}


@dataclass(frozen=True)
class Target:
    """A question whose object is the cone around (yaw_deg, 0) of frame `frame`."""

    question: str
    frame: int
    yaw_deg: float
    split: str


def turn(image: np.ndarray, turn_deg: float) -> np.ndarray:
    """The panorama (H, W, C) turned: what it showed at yaw y it shows at yaw y + turn_deg (a column roll; exact
    when turn_deg / 360 * W is a whole number of pixels)."""
    return np.roll(image, round(image.shape[1] * turn_deg / 360.0), axis=1)


def turned_yaw(yaw_deg: float, turn_deg: float) -> float:
    """Where a direction at yaw_deg lies after `turn`, in [-180, 180)."""
    return (yaw_deg + turn_deg + 180.0) % 360.0 - 180.0


def targets(questions, turn_deg: float = 0.0) -> list[Target]:
    """The questions with exactly one horizontal evidence face, their object at that face's centre, turned."""
    from omnieqa.projection import FACE_ANGLES

    out = []
    for q in questions:
        (face_id,) = q.evidence if len(q.evidence) == 1 else ("/",)
        frame, _, face = face_id.partition("/")
        if face in HORIZONTAL:
            out.append(Target(q.question, int(frame), turned_yaw(FACE_ANGLES[face][0], turn_deg), q.split))
    return out


def turned_folder(frames: list[Path], folder: Path, turn_deg: float) -> Path:
    """A folder episode of `frames` each turned by turn_deg (PNG, lossless), in the same order."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:02d}.png"), turn(cv2.imread(str(frame), cv2.IMREAD_COLOR), turn_deg))
    return folder


def hit_and_whole(selected, target: Target, radius_deg: float) -> tuple[bool, bool]:
    """Whether a selected view of the target's frame contains its centre (hit), and its whole cone (whole)."""
    from omnieqa.projection import contains_cone, in_view
    from omnieqa.projection.geometry import direction

    axis = direction(target.yaw_deg, 0.0)
    views = [v.spec.angles for v in selected if v.frame == target.frame and v.face is not None]
    return (any(in_view(axis[None], *angles)[0] for angles in views),
            any(contains_cone(axis, radius_deg, *angles) for angles in views))


def episodes(root: Path) -> dict:
    """{(set name, 'recorded' or 'turned'): (episode, targets)} for the labelled and the unseen rooms."""
    from omnieqa.episode import load_episode

    out = {}
    for name, path in (("labelled", evidence.DATA / "questions.json"), ("unseen", evidence.UNSEEN)):
        frames, questions = evidence.load_set(path)
        out[name, "recorded"] = (load_episode(evidence.episode_folder(frames, root / f"{name}-recorded")),
                                 targets(questions))
        out[name, "turned"] = (load_episode(turned_folder(frames, root / f"{name}-turned", TURN_DEG)),
                               targets(questions, TURN_DEG))
    return out


def table(label: str, pipelines: dict, sets: dict) -> list[dict]:
    """Rows {model, method, episode, split, n, hit, whole@r...} of every method on every set, printed as they
    come; `pipelines` maps the method names of `methods()` to pipelines of one model."""
    rows = []
    for variant in ("recorded", "turned"):
        for name, pipeline in pipelines.items():
            marks = {}
            for set_name in ("labelled", "unseen"):
                episode, asked = sets[set_name, variant]
                results = pipeline.select_many(episode, [t.question for t in asked])
                for t, result in zip(asked, results):
                    marks.setdefault(t.split, []).append([hit_and_whole(result.selected, t, r) for r in RADII])
            for split in ("fit", "test", "unseen"):
                got = np.array(marks[split])  # (questions, radii, (hit, whole))
                row = {"model": label, "method": name, "episode": variant, "split": split, "n": len(got),
                       "hit": float(got[:, 0, 0].mean()),
                       **{f"whole@{r:g}": float(got[:, i, 1].mean()) for i, r in enumerate(RADII)}}
                rows.append(row)
                print(f"{label:<11} {variant:<9} {name:<7} {split:<7} {row['n']:>3} {row['hit']:>5.2f} "
                      + " ".join(f"{row[f'whole@{r:g}']:>8.2f}" for r in RADII), flush=True)
    return rows


HEADER = (f"{'model':<11} {'episode':<9} {'method':<7} {'split':<7} {'n':>3} {'hit':>5} "
          + " ".join(f"{f'whole@{r:g}':>8}" for r in RADII))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["lite", "tiny-blip2"],
                        help="relevance model specs; tiny-blip2 is a randomly initialised BLIP-2 made here")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)

    import warnings

    from adaptive import model_spec, pipelines
    from omnieqa.models import load_model

    warnings.filterwarnings("ignore", message="method .* fine-tuned BLIP-2")
    tmp = tempfile.TemporaryDirectory()
    root = Path(tmp.name)
    sets = episodes(root)
    print(__doc__.split("\n\n")[2].replace("\n", " "))
    print(HEADER)
    for spec in args.models:
        spec, label = model_spec(spec, root)
        table(label, pipelines(spec, load_model(spec, device=args.device), root / f"cache-{label}", methods()), sets)
    return 0


if __name__ == "__main__":
    sys.exit(main())
