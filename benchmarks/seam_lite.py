"""Can the offline `lite` model see the seam room's crops? Match probability of a view centred on each object
against the straddling cube faces it is split over.

Renders the default seam episode (`omnieqa.render.seams.seam_episode`: 6 frames, 24 questions) unless --out
already holds it, encodes the 6 cube faces of every frame and, per question, one view centred on its object with
a field of view 5 degrees wider than the object, and prints per question: the centred view's probability, the
best of its evidence faces (the faces it straddles), the best face of the frames that hold no object of its
kind (lite cannot tell the rooms' colours, so other frames' beds would match "the bed in the blue room" too),
and whether the centred view outranks all of them. Run with the room named in the question (as the episode asks) and without.

    python benchmarks/seam_lite.py [--out runs/seams] [--size 256]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from omnieqa.images import read_image
from omnieqa.models import load_model
from omnieqa.projection import FACES, equirect_to_cubemap, equirect_to_perspective
from omnieqa.render.seams import load_seam_questions, seam_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="episode folder (default: a temporary one)")
    parser.add_argument("--size", type=int, default=256, help="view size in pixels")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="seams-")) / "episode"
    seam_episode(out)
    questions = load_seam_questions(out)
    frames = sorted({q.frame for q in questions})
    images = {k: read_image(out / f"{k:05d}-rgb.png") for k in frames}
    face_ids = [f"{k:06d}/{f}" for k in frames for f in FACES]
    faces = [face for k in frames for face in equirect_to_cubemap(images[k], args.size).values()]
    centred = [equirect_to_perspective(images[q.frame], q.yaw_deg, q.pitch_deg,
                                       min(max(q.width_deg, q.height_deg) + 5, 170), args.size) for q in questions]
    model = load_model("lite")
    face_features = model.encode(faces)
    centred_features = model.encode(centred)
    for label, texts in (("question names the room", [q.question for q in questions]),
                         ("object only", [f"Where is the {q.name}?" for q in questions])):
        face_p = model.score(face_features, texts).probability  # (Q, faces)
        centre_p = model.score(centred_features, texts).probability  # (Q, Q): the diagonal is each own view
        print(f"\n{label}")
        print(f"{'question':48s} {'centred':>8s} {'seam faces':>10s} {'no such':>9s}  wins")
        rows = []
        for i, q in enumerate(questions):
            own = [face_ids.index(v) for v in q.evidence]
            same_kind = {p.frame for p in questions if p.name == q.name}
            other = [j for j, v in enumerate(face_ids) if int(v.split("/")[0]) not in same_kind]
            c, s, e = centre_p[i, i], face_p[i, own].max(), face_p[i, other].max()
            rows.append((c, s, e))
            print(f"{texts[i]:48s} {c:8.3f} {s:10.3f} {e:9.3f}  {'yes' if c > max(s, e) else 'no'}")
        c, s, e = np.array(rows).T
        print(f"mean: centred {c.mean():.3f}, best seam face {s.mean():.3f}, best face of frames without one {e.mean():.3f}; "
              f"centred above its seam faces for {np.mean(c > s):.2f} of questions, above every face for "
              f"{np.mean(c > np.maximum(s, e)):.2f}")


if __name__ == "__main__":
    main()
