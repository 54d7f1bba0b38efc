"""Resumable evaluation runs: methods x K values x settings over OpenEQA questions.

Work is grouped by episode, so each episode's memory is built once and serves all its questions, methods of the
same relevance model and every K; relevance is scored once per (question, model, setting) and stored beside the
memories (`<cache>/scores/<score key>.json`, `EpisodeMemory.score_key`: the memory's content and the model's
scoring settings, from the model's one description), so method variants (`ours:tau=0.9`) re-select from stored scores and embeddings without recomputing
any relevance. Every prediction is appended to a JSONL file as soon as it exists (flushed and fsynced), keyed by
(question_id, method, k, setting): re-running the same command skips what is done, and a run killed at any
moment, SIGKILL included, resumes with nothing lost or duplicated (a torn last line is cut off and redone).
`shard=(i, n)` keeps the episodes whose position in the sorted episode list is i modulo n, so n machines can
share a run, each writing its own file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..answer import Answerer
from ..answer.spec import check_answerer_spec
from ..config import MethodConfig, load_method
from ..engines import WorkerJob
from ..checks import check_at_least, check_choice, check_device, check_folder, check_output_file
from ..errors import EpisodeError, ParameterError
from ..memory import KEEPS
from ..store import append_jsonl, cut_torn_line, default_cache_dir, read_jsonl, write_json
from ..models import Scores, load_model
from ..pipeline import MemoryPool, Pipeline
from ..progress import progress_bar
from ..residency import MemoryBudget
from ..projection.maps import check_interpolation
from .openeqa import SETTINGS, Question, by_episode, episode_path, load_setting, shard_episodes

Key = tuple[str, str, int, str]  # question_id, method, k, setting


class PredictionLog:
    """An append-only JSONL of predictions that survives being killed mid-write."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.keys: set[Key] = set()
        self.answerers: set[str] = set()  # every answerer a prediction here names
        for line in cut_torn_line(self.path).splitlines():  # a torn last line from a kill: it will be redone
            if line.strip():
                record = json.loads(line)
                self.keys.add(record_key(record))
                if record.get("answerer") is not None:
                    self.answerers.add(record["answerer"])
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def __contains__(self, key: Key) -> bool:
        return key in self.keys

    def append(self, record: dict) -> None:
        key = record_key(record)
        if key in self.keys:
            raise ValueError(f"prediction {key} is already in {self.path}")
        append_jsonl(self.path, record)
        self.keys.add(key)


def record_key(record: dict) -> Key:
    return record["question_id"], record["method"], int(record["k"]), record["setting"]


def read_predictions(paths: Sequence[str | Path]) -> list[dict]:
    """All complete records of one or more prediction files (a torn last line is ignored)."""
    return [record for path in paths for record in read_jsonl(path)]


class ScoreStore:
    """Relevance scores by (memory key, question), one JSON file per memory key, written atomically."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._loaded: dict[str, dict] = {}

    def _table(self, key: str) -> dict:
        if key not in self._loaded:
            path = self.root / f"{key}.json"
            try:
                self._loaded[key] = json.loads(path.read_text())
            except (OSError, ValueError):
                self._loaded[key] = {}
        return self._loaded[key]

    @staticmethod
    def _id(question: str) -> str:
        return hashlib.sha256(question.encode()).hexdigest()[:24]

    def get(self, key: str, question: str) -> Scores | None:
        row = self._table(key).get(self._id(question))
        if row is None:
            return None
        probability = None if row["probability"] is None else np.array([row["probability"]], dtype=np.float32)
        return Scores(np.array([row["score"]], dtype=np.float32), probability)

    def put(self, key: str, question: str, scores: Scores) -> None:
        table = self._table(key)
        table[self._id(question)] = {"score": scores.score[0].tolist(), "probability":
                                     None if scores.probability is None else scores.probability[0].tolist()}
        write_json(self.root / f"{key}.json", table)


Method = str | MethodConfig  # a --method spec (`config.load_method` parses it) or a parsed config


def method_configs(methods: Sequence[Method], interpolation: str | None = None) -> list[MethodConfig]:
    """The configs of a run's methods, specs parsed by `load_method` (the one parser of method specs), with
    `interpolation` (None: each method's own) applied."""
    return [(m if isinstance(m, MethodConfig) else load_method(m)).override(interpolation=interpolation)
            for m in methods]


@dataclass
class RunSummary:
    written: int = 0
    skipped: int = 0
    missing_episodes: dict[str, int] = field(default_factory=dict)  # episode -> questions affected


def check_run(questions: Sequence[Question], methods: Sequence[Method], ks: Sequence[int], settings: Sequence[str],
              frames_root: str | Path, out: str | Path, shard: tuple[int, int] = (0, 1),
              cache_dir: str | Path | None = None, device: str | None = None, keep: str = "all",
              interpolation: str | None = None, answerer: str | None = None) -> list[MethodConfig]:
    """Check a run's settings and that it has something to do, before any model loads (the method configs are
    returned, with `interpolation` applied): an error when no episode of this shard is under `frames_root` and no
    prediction is done yet, and when `out` holds predictions of another answerer or configuration (resuming would
    count them as done and mix them into one file; see `check_resumable`)."""
    for setting in settings:
        check_choice(setting, SETTINGS, "setting")
    for k in ks:
        check_at_least(k, 1, "k")
    check_choice(keep, KEEPS, "keep")
    if interpolation is not None:
        check_interpolation(interpolation)
    configs = method_configs(methods, interpolation)
    check_device(device)
    check_folder(cache_dir or default_cache_dir(), "the memory cache")
    check_output_file(out, "the predictions file")
    if not questions:
        raise ParameterError("no questions selected (check --source, --subset, --questions and --limit)")
    episodes = shard_episodes(list(by_episode(questions)), shard)
    root = Path(frames_root)
    done = PredictionLog(out)
    if done.keys:
        # records name the answerer as it spells itself (hf:hf:<id> is hf:<id>)
        check_resumable(done, answerer and str(check_answerer_spec(answerer)), run_configuration(configs, keep))
    if not any(episode_path(root, e) is not None for e in episodes) and not done.keys:
        problem = ("folder not found" if not root.is_dir() else
                   f"none of the {len(episodes)} episodes of this run is in it (expected folders or recordings "
                   f"such as {root / episodes[0]} or {root / episodes[0]}.mp4)" if episodes else "this shard has no episodes")
        raise EpisodeError(root, f"frames root: {problem}; nothing to predict")
    return configs


def run_configuration(configs: Sequence[MethodConfig], keep: str) -> dict:
    """What decides a run's predictions besides their keys and the answerer: every method's resolved configuration
    by name (candidates, face size, interpolation, relevance model, selector and its thresholds, refinement: the
    preset with the method's variant and `--interpolation` applied) and the memory's `keep`."""
    return {"keep": keep,
            "methods": {c.name: c.model_dump(mode="json", exclude={"name", "description"}) for c in configs}}


def manifest_path(out: str | Path) -> Path:
    """A run's manifest, `<out>.run.json`: what it set out to predict and its configuration."""
    return Path(f"{out}.run.json")


def recorded_configuration(out: str | Path) -> dict | None:
    """The configuration the manifest of `out` records (None: no manifest, one that predates the field, or one
    that is not JSON)."""
    try:
        manifest = json.loads(manifest_path(out).read_text())
    except (OSError, ValueError):
        return None
    configuration = manifest.get("configuration") if isinstance(manifest, dict) else None
    return configuration if isinstance(configuration, dict) else None


def first_difference(was, now, path: str = "") -> tuple[str, object, object] | None:
    """The first (dotted path, was, now) where two JSON values differ, nested objects walked key by key (the
    path is "" where the values themselves differ); None when equal."""
    if isinstance(was, dict) and isinstance(now, dict):
        for key in [*was, *(k for k in now if k not in was)]:
            found = first_difference(was.get(key), now.get(key), f"{path}.{key}" if path else key)
            if found:
                return found
        return None
    return None if was == now else (path, was, now)


def check_resumable(log: PredictionLog, answerer: str | None, configuration: dict) -> None:
    """Refuse to append to `log` what would not be comparable with the predictions already there: answers of
    another answerer (every record names its own), or a configuration (`run_configuration`) that differs from
    the one its manifest records: another `--keep`, or a method of the same name resolved otherwise (another
    `--interpolation`, or a preset changed since). Methods new to the file are not compared; manifests that
    predate the recorded configuration are not checked."""
    out, made_by = log.path, log.answerers
    if answerer is not None and made_by and made_by != {answerer}:
        raise ParameterError(f"{out}: its predictions were made with --answerer {', '.join(sorted(made_by))}; this "
                             f"run asks for {answerer}. Resume with the same answerer or write to another --out")
    recorded = recorded_configuration(out)
    if not recorded:
        return
    pairs = [("--keep", recorded.get("keep"), configuration["keep"])]
    pairs += [(f"method {name!r}: ", recorded["methods"][name], config)
              for name, config in configuration["methods"].items() if name in recorded.get("methods", {})]
    for label, was, now in pairs:
        found = first_difference(was, now)
        if found:
            path, was, now = found
            raise ParameterError(f"{out}: its predictions were made with {label}{path} {json.dumps(was)}; this run "
                                 f"asks for {json.dumps(now)}. Resume with the same settings or write to another "
                                 f"--out")


@dataclass
class EpisodeGroup:
    """The work of one episode: its questions, the K values, and per setting the prediction keys still missing."""

    episode_id: str
    questions: list[Question]
    ks: list[int]
    pending: dict[str, set[Key]]  # setting -> keys to predict, in the order the settings run


@dataclass
class Selected:
    """One selection ready to be answered: made by a worker, answered and logged by the driver."""

    question: Question
    method: str
    setting: str
    frames: int
    result: object  # SelectionResult
    pixels: list[np.ndarray]


@dataclass
class GroupResult:
    episode_id: str
    selected: list[Selected]
    missing: tuple[str, str] | None = None  # (path, problem) of the EpisodeError that stopped the group


@dataclass(frozen=True)
class SelectionJob:
    """What an `EpisodeWorker` needs to select for a run's episode groups (plain data: a Ray engine sends it to its
    actors): the methods (specs or parsed configs), the settings in the order they run, and the memory settings
    of `omnieqa.memory.build_memory`."""

    methods: tuple[Method, ...]
    settings: tuple[str, ...]
    frames_root: str | Path
    cache_dir: str | Path | None = None
    device: str | None = None
    keep: str = "all"
    interpolation: str | None = None  # None: each method's own
    recording: object = None  # RecordingOptions of the episodes that are recordings (None: the defaults)
    budget: MemoryBudget = MemoryBudget()  # where the memories' states are kept (`omnieqa.residency`)

    def worker_job(self) -> WorkerJob:
        """This job as an engine runs it: each process or actor builds one `EpisodeWorker` of it."""
        return WorkerJob(EpisodeWorker, self)


class EpisodeWorker:
    """Selection for episode groups: the relevance models loaded once, one episode's memories open at a time.
    What an engine runs, in this process or in an actor; it never writes predictions."""

    def __init__(self, job: SelectionJob):
        self.configs = method_configs(job.methods, job.interpolation)
        self.job = job
        models: dict[str, object] = {}
        pool = MemoryPool(size=2 * len(job.settings))  # one episode's memories in every setting, shared by methods
        self.pipelines = []
        for config in self.configs:
            if config.model is not None and config.model not in models:
                models[config.model] = load_model(config.model, device=job.device)
            self.pipelines.append(Pipeline(config, model=models.get(config.model), device=job.device,
                                           cache_dir=job.cache_dir, keep=job.keep, show_progress=False,
                                           memories=pool, budget=job.budget))
        self.scores = ScoreStore(Path(job.cache_dir or default_cache_dir()) / "scores")

    def run(self, group: EpisodeGroup) -> GroupResult:
        out = GroupResult(group.episode_id, [])
        for setting, pending in group.pending.items():
            try:
                episode = load_setting(self.job.frames_root, group.episode_id, setting, recording=self.job.recording,
                                       cache_dir=self.job.cache_dir)
            except EpisodeError as exc:
                out.missing = (str(exc.path), exc.problem)
                return out
            for config, pipeline in zip(self.configs, self.pipelines):
                todo = [q for q in group.questions
                        if any((q.question_id, config.name, k, setting) in pending for k in group.ks)]
                if not todo:
                    continue
                results = pipeline.select_many(episode, [q.question for q in todo], group.ks,
                                               score_cache=self.scores)
                for position, result in enumerate(results):
                    q = todo[position // len(group.ks)]
                    if (q.question_id, config.name, result.k, setting) in pending:
                        out.selected.append(Selected(q, config.name, setting, len(episode), result,
                                                     pipeline.materialize(episode, result)))
        return out


def run_evaluation(questions: Sequence[Question], methods: Sequence[Method], ks: Sequence[int],
                   settings: Sequence[str], frames_root: str | Path, answerer: Answerer, out: str | Path,
                   shard: tuple[int, int] = (0, 1), strict: bool = False, cache_dir: str | Path | None = None,
                   device: str | None = None, show_progress: bool = True, report=print, keep: str = "all",
                   interpolation: str | None = None, engine=None, recording=None,
                   budget: MemoryBudget = MemoryBudget()) -> RunSummary:
    """Run (or resume) an evaluation; see the module docstring. `report(message)` receives warnings such as a
    missing episode folder (once per episode, with the number of questions it affects). `keep` and
    `interpolation` (None: each method's own) are the memory settings of `omnieqa.memory.build_memory`. `engine`
    (an `omnieqa.engines` engine, default local) runs the selections; answers and the predictions file stay here.
    `recording` (RecordingOptions) samples the episodes that are recordings; `budget` places the memories' states."""
    here = engine is None or engine.local_device  # a Ray engine checks its actors' device on the cluster
    configs = {c.name: c for c in check_run(questions, methods, ks, settings, frames_root, out, shard, cache_dir,
                                            device if here else None, keep, interpolation, answerer.spec)}
    if engine is None:
        from ..engines.local import LocalEngine

        engine = LocalEngine()
    log = PredictionLog(out)
    configuration = run_configuration(list(configs.values()), keep)
    if log.keys:  # the methods this run leaves out keep their record, for the runs that resume them
        configuration["methods"] = {**(recorded_configuration(out) or {}).get("methods", {}),
                                    **configuration["methods"]}
    _write_manifest(manifest_path(out), questions, list(configs), ks, settings, shard, answerer.spec, configuration)
    groups = by_episode(questions)
    summary = RunSummary()
    episodes = shard_episodes(list(groups), shard)
    work = []
    for episode_id in episodes:
        qs = groups[episode_id]
        pending = {}
        for setting in settings:
            keys = {(q.question_id, c, k, setting) for q in qs for c in configs for k in ks} - log.keys
            summary.skipped += len(qs) * len(configs) * len(ks) - len(keys)
            if keys:
                pending[setting] = keys
        if pending:
            work.append(EpisodeGroup(episode_id, qs, list(ks), pending))
    job = SelectionJob(tuple(methods), tuple(settings), frames_root, cache_dir, device, keep, interpolation, recording,
                       budget)
    for outcome in progress_bar(engine.run_groups(job.worker_job(), work), len(work), "episodes",
                                enabled=show_progress):
        for item in outcome.selected:
            reply = answerer.answer(item.question.question, item.pixels)
            item.result.seconds["answer"] = reply.seconds
            log.append(_record(item.question, configs[item.method], item.setting, item.frames, item.result, reply,
                               answerer.spec))
            summary.written += 1
        if outcome.missing:
            exc = EpisodeError(*outcome.missing)
            if strict:
                raise exc
            summary.missing_episodes[outcome.episode_id] = len(groups[outcome.episode_id])
            report(f"warning: {exc} ({len(groups[outcome.episode_id])} questions skipped)")
    if not summary.written and not summary.skipped:
        raise EpisodeError(frames_root, f"frames root: none of the {len(summary.missing_episodes)} episodes of "
                                        "this run could be loaded from it; no predictions were made")
    return summary


def _record(q: Question, config: MethodConfig, setting: str, frames: int, result, reply, answerer: str) -> dict:
    rows = result.to_json()["selected"]
    selection = {"views": [r["view"] for r in rows],
                 "scores": None if result.score is None else [r["score"] for r in rows],
                 "probabilities": None if result.probability is None else [r["probability"] for r in rows],
                 "fallback": result.selection.fallback}
    if result.refined is not None:
        selection["refined_from"] = [r["refined_from"] for r in rows]
    return {
        "question_id": q.question_id, "method": config.name, "k": result.k, "setting": setting,
        "episode": q.episode_history, "category": q.category, **q.judge_fields,  # as the file holds them, as the judge sends them
        "prediction": reply.text, "answerer": answerer, "model": config.model,
        "frames": frames, "candidates": len(result.views), "selection": selection,
        "tokens": {"prompt": reply.prompt_tokens, "completion": reply.completion_tokens},
        "seconds": {k: round(v, 6) for k, v in result.seconds.items()},
    }


def _write_manifest(path: Path, questions, methods, ks, settings, shard, answerer: str,
                    configuration: dict) -> None:
    manifest = {"questions": [q.question_id for q in questions], "methods": list(methods), "ks": list(ks),
                "settings": list(settings), "shard": list(shard), "answerer": answerer,
                "configuration": configuration,
                "categories": {q.question_id: q.category for q in questions}}
    write_json(path, manifest)
