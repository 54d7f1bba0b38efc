"""`omnieqa train filter` and `train run`: the question filter and the LoRA fine-tuning of BLIP-2 ITM."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config.parts import AnswererPart, JudgePart, RunPart, TrainPart
from ..errors import ParameterError, resumable
from .app import app, existing_files, openai_model, show_progress, user_errors
from .options import pick, required, takes

train_app = typer.Typer(no_args_is_help=True, help="Fine-tune BLIP-2 ITM on VQAv2 (filter, run).")
app.add_typer(train_app, name="train")
_DATA = ("vqav2", "split", "images")
# TrainConfig's own fields, which `train run` passes on as they are
_TRAINING = ("base", "epochs", "lr", "batch_size", "grad_accum", "qformer_chunk", "checkpoint_every", "max_steps",
             "val_fraction", "seed")


@train_app.command("filter")
@user_errors
@resumable()
@takes(training=pick(TrainPart, *_DATA, "verified", "questions_per_request"), judging=pick(JudgePart, "judge"),
       answering=pick(AnswererPart, "base_url"), run=pick(RunPart, "out", "quiet"))
def train_filter(*, training: TrainPart, judging: JudgePart, answering: AnswererPart, run: RunPart):
    """Label VQAv2 questions with an LLM; with --verified, drop the GENERIC ones from the training pairs (--out: a
    folder for the labels cache, the GENERIC list and the filtered pairs)."""
    from ..answer.openai_api import OpenAIAnswerer
    from ..checks import check_at_least, check_folder
    from ..training.question_filter import classify, write_generic
    from ..training.vqav2 import load_pairs

    out = required(run.out, "--out")
    model_name = openai_model(judging.judge, "labeller")
    check_at_least(training.questions_per_request, 1, "--questions-per-request")
    check_folder(out, "the output folder (--out)")
    if training.verified:
        existing_files([training.verified])
    pairs = load_pairs(training.vqav2, training.split, training.images)
    out.mkdir(parents=True, exist_ok=True)
    if training.verified:
        kept = _write_verified(pairs, training.verified, out / "train_pairs.jsonl")
        typer.echo(f"{len(pairs)} pairs in, {kept} out: {out / 'train_pairs.jsonl'}")
        return
    llm = OpenAIAnswerer(model_name, base_url=answering.base_url)
    labels = classify([p.question for p in pairs], llm, out / "question_labels.jsonl",
                      training.questions_per_request, show_progress=show_progress(run.quiet))
    n_generic = write_generic(labels, out / "generic_questions.txt")
    typer.echo(f"{len(pairs)} pairs, {len(labels)} distinct questions: {n_generic} GENERIC, listed in "
               f"{out / 'generic_questions.txt'} for you to verify; then rerun with --verified FILE")


def _write_verified(pairs: list, verified: Path, path: Path) -> int:
    """Write the pairs whose question the verified GENERIC list does not name to `path`; how many they are."""
    import json

    from ..training.question_filter import apply_verified, read_verified

    kept = apply_verified(pairs, read_verified(verified))
    with path.open("w") as f:
        for p in kept:
            f.write(json.dumps({"image": str(p.image), "question": p.question}) + "\n")
    return len(kept)


@train_app.command("run")
@user_errors
@resumable()
@takes(training=pick(TrainPart, *_DATA, "pairs", *_TRAINING), run=pick(RunPart, "out", "device", "quiet"))
def train_run(*, training: TrainPart, run: RunPart):
    """Fine-tune with LoRA and the supervised contrastive ITM loss; resumes from the newest checkpoint (--out: a
    folder for the metrics, checkpoints and adapter)."""
    from pydantic import ValidationError

    from ..checks import check_at_least, check_device, check_folder
    from ..training.trainer import Example, TrainConfig, Trainer
    from ..training.vqav2 import load_pairs

    out = required(run.out, "--out")
    try:
        config = TrainConfig(**{name: getattr(training, name) for name in _TRAINING})
    except ValidationError as exc:
        error = exc.errors()[0]
        raise ParameterError(f"--{str(error['loc'][0]).replace('_', '-')} {error.get('input')!r}: "
                             f"{error['msg']}") from None
    check_at_least(training.max_steps, 1, "--max-steps")
    check_device(run.device)
    check_folder(out, "the output folder (--out)")
    if training.pairs:
        examples = _read_pairs(training.pairs)
    else:
        examples = [Example(p.image, p.question) for p in load_pairs(training.vqav2, training.split, training.images)]
    adapter = Trainer(config, examples, out, run.device, show_progress=show_progress(run.quiet)).fit()
    from ..models.spec import Source

    typer.echo(f"adapter: {adapter}  (use it as --model blip2:{Source.loaded(training.base)}+local:{adapter})")


def _read_pairs(path: Path) -> list:
    """The (image, question) pairs of a `train filter` output file."""
    import json as json_lib

    from ..errors import FileError
    from ..training.trainer import Example

    existing_files([path])
    examples = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            record = json_lib.loads(line)
            examples.append(Example(Path(record["image"]), record["question"]))
        except (ValueError, KeyError, TypeError):
            raise FileError(path, f"line {number} is not a JSON object with image and question") from None
    return examples
