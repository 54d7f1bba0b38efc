"""VQAv2 as users download it: (COCO image, question) pairs for fine-tuning the relevance model.

    <root>/v2_OpenEnded_mscoco_<split>_questions.json    {"questions": [{"image_id", "question", "question_id"}]}
    <root>/v2_mscoco_<split>_annotations.json            {"annotations": [{"question_id", "image_id", ...}]}
    <images>/COCO_<split>2014_<image_id:012d>.jpg         the COCO images (default <root>/<split>2014/)

Only questions that have an annotation are used (the test splits have none and are not for training).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..errors import OmniEQAError


class DatasetError(OmniEQAError):
    """A missing or malformed dataset file; the message names it."""


@dataclass(frozen=True)
class Pair:
    image: Path
    question: str
    question_id: int
    image_id: int


def questions_file(root: Path, split: str) -> Path:
    return root / f"v2_OpenEnded_mscoco_{split}_questions.json"


def annotations_file(root: Path, split: str) -> Path:
    return root / f"v2_mscoco_{split}_annotations.json"


def image_path(images: Path, split: str, image_id: int) -> Path:
    return images / f"COCO_{split}2014_{image_id:012d}.jpg"


def _read_json(path: Path, key: str) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found (download VQAv2 from its site and unpack it there)")
    try:
        data = json.loads(path.read_text())[key]
    except (ValueError, KeyError, TypeError):
        raise DatasetError(f"{path}: not a VQAv2 file (expected a JSON object with a {key!r} list)") from None
    return data


def load_pairs(root: str | Path, split: str = "train", images: str | Path | None = None,
               check_images: bool = True) -> list[Pair]:
    """All annotated (image, question) pairs of a split, in question-file order."""
    root = Path(root)
    images = Path(images) if images else root / f"{split}2014"
    questions = _read_json(questions_file(root, split), "questions")
    annotated = {a["question_id"] for a in _read_json(annotations_file(root, split), "annotations")}
    pairs = [Pair(image_path(images, split, q["image_id"]), q["question"].strip(), q["question_id"], q["image_id"])
             for q in questions if q["question_id"] in annotated]
    if check_images:
        for image in sorted({p.image for p in pairs}):
            if not image.is_file():
                raise DatasetError(f"{image}: COCO image not found (pass the folder holding "
                                   f"COCO_{split}2014_*.jpg)")
    return pairs
