"""The OpenEQA question set (shipped with the package, MIT, facebookresearch/open-eqa) and its episodes.

`load_questions("hm3d")` gives the 557 HM3D questions of the paper (63 episodes, 7 categories); `subset="a-eqa"`
the 184 of the A-EQA subset. Episodes are resolved under a frames root laid out as OpenEQA distributes them
(`<root>/hm3d-v0/000-hm3d-BFRyYbPCCPE/00000-rgb.png ...`), with equirectangular renderings or OpenEQA's own
perspective frames, in the paper's two observation settings: `original` and `no-rotation`.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from importlib import resources
from pathlib import Path
from typing import Iterable, Literal

from pydantic import BaseModel, ConfigDict, ValidationError

from ..episode import Episode, drop_rotation_frames, load_episode
from ..checks import check_choice
from ..config import _first_error
from ..errors import EpisodeError, FileError, ParameterError, read_json_file

Setting = Literal["original", "no-rotation"]
SETTINGS: tuple[str, ...] = ("original", "no-rotation")
CATEGORIES = {  # the paper's column codes, in its order
    "object recognition": "OR", "attribute recognition": "AR", "object state recognition": "OSR",
    "object localization": "OL", "spatial understanding": "SU", "functional reasoning": "FR",
    "world knowledge": "WK",
}


class Question(BaseModel):
    """One OpenEQA record, every string exactly as the question file holds it: OpenEQA's scripts send the
    question, answer and extra answers unstripped to the answerer and the judge (7 HM3D questions end in a space),
    so stripping them would change the judge's prompts."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    question_id: str
    question: str
    answer: str
    category: str
    episode_history: str
    extra_answers: tuple[str, ...] | None = None

    @property
    def judge_fields(self) -> dict:
        """{"question", "answer", "extra_answers"} as the judge formats them (extra_answers a list, or None where
        the record has none, as OpenEQA's `evaluate-predictions.py` passes them)."""
        return {"question": self.question, "answer": self.answer,
                "extra_answers": None if self.extra_answers is None else list(self.extra_answers)}

    @property
    def source(self) -> str:
        return self.episode_history.split("-", 1)[0]  # "hm3d" or "scannet"

    @property
    def category_code(self) -> str:
        return CATEGORIES.get(self.category, self.category)


def _data_text(name: str) -> str:
    return resources.files("omnieqa.evaluation").joinpath(f"data/{name}").read_text()


def load_questions(source: str = "hm3d", subset: str | None = None, path: str | Path | None = None
                   ) -> list[Question]:
    """Questions filtered by source ("hm3d", "scannet" or "all") and optionally the "a-eqa" subset.

    path: another file in the same schema instead of the shipped one.
    """
    check_choice(subset, (None, "a-eqa"), "subset")
    raw = _read_question_file(Path(path)) if path else json.loads(_data_text("open-eqa-v0.json"))
    questions = []
    for i, record in enumerate(raw):
        try:
            questions.append(Question.model_validate(record))
        except ValidationError as exc:
            raise FileError(path or "open-eqa-v0.json", f"record {i}: {_first_error(exc)}") from None
    if source != "all":
        questions = [q for q in questions if q.source == source]
    if subset == "a-eqa":
        ids = set(json.loads(_data_text("open-eqa-v0-184-questions.json")))
        questions = [q for q in questions if q.question_id in ids]
    return questions


def _read_question_file(path: Path) -> list:
    raw = read_json_file(path, "the question file")
    if not isinstance(raw, list):
        raise FileError(path, "not a question file: expected a JSON list of OpenEQA records")
    return raw


def by_episode(questions: Iterable[Question]) -> dict[str, list[Question]]:
    """Questions grouped by episode, episodes in first-seen order."""
    groups: dict[str, list[Question]] = defaultdict(list)
    for q in questions:
        groups[q.episode_history].append(q)
    return dict(groups)


def shard_episodes(episodes: Iterable[str], shard: tuple[int, int]) -> list[str]:
    """Machine i's share of n (shard = (i, n)): every n-th episode in sorted order, starting at the i-th."""
    i, n = shard
    if not (n >= 1 and 0 <= i < n):
        raise ParameterError(f"shard {i}/{n}: must be i/n with 0 <= i < n")
    return [e for j, e in enumerate(sorted(episodes)) if j % n == i]


def category_counts(questions: Iterable[Question]) -> Counter:
    return Counter(q.category for q in questions)


def episode_path(frames_root: str | Path, episode_history: str) -> Path | None:
    """Where an episode lies under a frames root: its folder (of frames, or a ROS 2 bag), else a recording named
    after it (`<episode history>.mp4`, `.bag`, `.mcap`, ...: `omnieqa.recordings`); None when there is neither."""
    from ..recordings import RECORDING_SUFFIXES

    path = Path(frames_root) / episode_history
    if path.is_dir():
        return path
    return next((p for p in (path.with_name(path.name + s) for s in RECORDING_SUFFIXES) if p.is_file()), None)


def load_setting(frames_root: str | Path, episode_history: str, setting: str, rotation_tolerance: float = 0.05,
                 recording=None, cache_dir: str | Path | None = None) -> Episode:
    """The episode in an observation setting; raises EpisodeError when it is not under the frames root. A recording
    is sampled as `recording` (RecordingOptions) says and extracted under `cache_dir`."""
    check_choice(setting, SETTINGS, "setting")
    path = episode_path(frames_root, episode_history)
    if path is None:
        raise EpisodeError(Path(frames_root) / episode_history, "episode folder (or recording) not found")
    episode = load_episode(path, recording=recording, cache_dir=cache_dir)
    return drop_rotation_frames(episode, rotation_tolerance).episode if setting == "no-rotation" else episode
