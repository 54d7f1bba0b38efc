"""The `omnieqa` command line."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import OmniEQAError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Question-conditioned viewpoint selection from 360-degree episodes.")
err = Console(stderr=True)


@app.callback()
def _quiet_libraries() -> None:
    # transformers draws its own bar for every checkpoint it loads; ours already say what is happening.
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()


def user_errors(command):
    """Print a user's error on one line and exit with code 2 instead of a traceback."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except (OmniEQAError, ValueError) as exc:
            err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(code=2) from None

    return wrapper


_ENGINE = typer.Option("local", "--engine", help="local (this process: decoding in threads ahead of the model) "
                                                 "or ray (a Ray cluster; pip install 'omnieqa[ray]').")
_RAY_ADDRESS = typer.Option(None, "--ray-address", help="With --engine ray: the cluster's head, host:port, "
                                                        "ray://host:port or auto [default: start a local Ray].")
_ACTORS = typer.Option(1, "--actors", help="With --engine ray: actors holding the model (one GPU each on "
                                           "GPU nodes).")


def _ray_options(engine: str, ray_address: Optional[str], actors: int) -> None:
    from .engines import EngineError, check_engine

    check_engine(engine)
    if engine != "ray" and (ray_address is not None or actors != 1):
        raise EngineError("--ray-address and --actors apply only with --engine ray")
    if actors < 1:
        raise EngineError(f"--actors must be at least 1, got {actors}")


@app.command()
@user_errors
def ingest(
    episodes: Optional[list[Path]] = typer.Argument(None, help="Episode folders: frames in time order, or OpenEQA "
                                                               "episodes."),
    episodes_root: Optional[Path] = typer.Option(None, "--episodes-root", help="Also ingest every episode folder "
                                                 "below this one (outputs in --out/<path below it>)."),
    out: Path = typer.Option(Path("runs/ingest"), "--out", "-o", help="Output folder (with several episodes: one "
                                                                      "subfolder each)."),
    face_size: Optional[int] = typer.Option(None, help="Cube face size in px [default: frame width / 4]."),
    no_rotation: bool = typer.Option(False, "--no-rotation", help="Drop frames turned in place (needs poses)."),
    interpolation: str = typer.Option("bilinear", help="nearest, bilinear or bicubic."),
    save_faces: bool = typer.Option(False, "--save-faces", help="Also write every face as a PNG."),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="Relevance model spec (blip2:<id or folder>"
                                        "[+<adapter>], clip:..., siglip:..., lite): build the episode's memory."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Memory cache folder [default: $OMNIEQA_CACHE or "
                                         "~/.cache/omnieqa]."),
    keep: str = typer.Option("all", help="all, or embeddings: a disk budget that recomputes vision states on "
                                         "demand."),
    device: Optional[str] = typer.Option(None, help="cpu, cuda, cuda:1 ... [default: cuda when available]."),
    engine: str = _ENGINE, ray_address: Optional[str] = _RAY_ADDRESS, actors: int = _ACTORS,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Project every frame of the episodes to cube faces, build their memories with --model, write contact
    sheets."""
    from .ingest import find_episodes, ingest_many

    _ray_options(engine, ray_address, actors)
    folders = list(episodes or []) + (find_episodes(episodes_root) if episodes_root else [])
    if not folders:
        raise typer.BadParameter("give at least one EPISODE folder or --episodes-root")
    relevance = runner = None
    if model is not None:
        from .engines import default_batch_frames
        from .models import load_model

        if engine == "ray":
            from .engines.ray_engine import RayEngine, connect

            connect(ray_address)  # an unreachable cluster fails here, before any model loads
            runner = RayEngine(model, device, default_batch_frames(device), actors, ray_address)
            relevance = load_model(model, device="cpu")  # the driver only plans: the memory keys
        else:
            from .engines.local import LocalEngine

            relevance = load_model(model, device=device)
            runner = LocalEngine(relevance, default_batch_frames(device))
    results, report = ingest_many(folders, out, relevance, runner, episodes_root, face_size, no_rotation,
                                  interpolation, cache, keep, show_progress=not quiet and sys.stderr.isatty(),
                                  save_faces=save_faces)
    if report is not None:
        typer.echo(f"encoded {report.frames} frames in {report.seconds:.2f} s ({report.frames_per_second:.1f} "
                   f"frames/s, {engine} engine)")
    for result in results:
        typer.echo(f"{result.episode}: {result.frames} frames -> {result.views} views of {result.face_size}px "
                   f"in {result.seconds:.2f} s")
        if result.memory:
            typer.echo(f"memory: {result.memory} ({result.memory_bytes / 1e6:.1f} MB)")
        typer.echo(f"contact sheet: {result.contact_sheet}")


@app.command()
@user_errors
def project(
    image: Path = typer.Argument(..., help="An equirectangular (2:1) image."),
    out: Path = typer.Option(Path("runs/project"), "--out", "-o", help="Output folder."),
    face_size: Optional[int] = typer.Option(None, help="Cube face size in px [default: image width / 4]."),
    interpolation: str = typer.Option("bilinear", help="nearest, bilinear or bicubic."),
):
    """Write the six cube faces of one panorama as PNG files."""
    from .episode import Frame
    from .images import image_size, write_image
    from .views import frame_faces

    size = face_size or max(1, image_size(image)[0] // 4)
    faces = frame_faces(Frame(0, image), size, interpolation)
    for name, pixels in faces.items():
        typer.echo(write_image(out / f"{image.stem}_{name}.png", pixels))


_EPISODE = typer.Argument(..., help="Episode folder: frames in time order, or an OpenEQA episode.")
_QUESTION = typer.Argument(..., help="The question about the episode.")
_METHOD = typer.Option("ours", "--method", help="Preset: multi-frame, rag-blip, rag-blip-cube, mmr, ours, "
                                                 "reqa-style.")
_MODEL = typer.Option(None, "--model", "-m", help="Relevance model spec, overriding the preset's.")
_K = typer.Option(None, "-k", help="How many views [default: the preset's, 5].")
_GAMMA = typer.Option(None, help="DAGS score threshold (on the probability, or on the score for models without "
                                 "one: CLIP, lite).")
_TAU = typer.Option(None, help="DAGS similarity threshold.")
_FACE_SIZE = typer.Option(None, help="Cube face size in px [default: frame width / 4].")
_CANDIDATES = typer.Option(None, help="cube or frames, overriding the preset's (perspective episodes always use "
                                      "frames).")
_OUT = typer.Option(None, "--out", "-o", help="Write selection.json, the views and report.html.")
_JSON = typer.Option(False, "--json", help="Print exactly one JSON object to stdout.")
_SCORES = typer.Option(False, "--scores", help="With --json: include every candidate's scores.")
_NO_INGEST = typer.Option(False, "--no-ingest", help="Use only an existing memory; fail if there is none.")
_CACHE = typer.Option(None, "--cache", help="Memory cache folder.")
_DEVICE = typer.Option(None, help="cpu, cuda, cuda:1 ... [default: cuda when available].")
_QUIET = typer.Option(False, "--quiet", "-q", help="No progress bars.")


def _select(episode, question, method, model, k, gamma, tau, face_size, candidates, cache, device, quiet, as_json,
            no_ingest, materialize):
    """The shared part of `select` and `ask`: (config, episode, selection result, selected pixels or None)."""
    import warnings

    from .config import load_preset
    from .episode import load_episode
    from .pipeline import Pipeline

    config = load_preset(method).override(model=model, k=k, gamma=gamma, tau=tau, face_size=face_size,
                                          candidates=candidates)
    ep = load_episode(episode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipeline = Pipeline(config, device=device, cache_dir=cache, show_progress=not quiet and not as_json
                            and sys.stderr.isatty(), require_memory=no_ingest)
    for warning in caught:
        err.print(f"[yellow]warning:[/] {warning.message}", highlight=False)
    result = pipeline.select(ep, question)
    pixels = pipeline.materialize(ep, result) if materialize else None
    return config, ep, result, pixels


def _report(out, config, ep, result, pixels, extra=None):
    from .report import write_selection_report

    gamma_line = config.selector.gamma if config.selector.name == "dags" else None
    return write_selection_report(out, ep, result, pixels, config.model, gamma_line, extra)


@app.command()
@user_errors
def select(episode: Path = _EPISODE, question: str = _QUESTION, method: str = _METHOD, model: Optional[str] = _MODEL,
           k: Optional[int] = _K, gamma: Optional[float] = _GAMMA, tau: Optional[float] = _TAU,
           face_size: Optional[int] = _FACE_SIZE, candidates: Optional[str] = _CANDIDATES,
           out: Optional[Path] = _OUT, as_json: bool = _JSON, scores: bool = _SCORES, no_ingest: bool = _NO_INGEST,
           cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE, quiet: bool = _QUIET):
    """Choose the K views of an episode that best answer a question, and show why."""
    import json as json_lib

    config, ep, result, pixels = _select(episode, question, method, model, k, gamma, tau, face_size, candidates,
                                         cache, device, quiet, as_json, no_ingest, materialize=out is not None)
    report = _report(out, config, ep, result, pixels) if out else None
    if as_json:
        typer.echo(json_lib.dumps(result.to_json(candidates=scores)))
        return
    _print_selection(result)
    if report:
        typer.echo(f"report: {report}")


@app.command()
@user_errors
def ask(episode: Path = _EPISODE, question: str = _QUESTION, method: str = _METHOD, model: Optional[str] = _MODEL,
        answerer: str = typer.Option(..., "--answerer", "-a", help="hf:<hub id or folder>, openai:<model> or "
                                     "blind:<answerer spec>."),
        base_url: Optional[str] = typer.Option(None, help="openai: server URL [default: $OPENAI_BASE_URL]; the "
                                               "key comes from $OPENAI_API_KEY."),
        prompt: Optional[Path] = typer.Option(None, help="Prompt template with {question} [default: OpenEQA's "
                                              "multi-frame prompt]."),
        k: Optional[int] = _K, gamma: Optional[float] = _GAMMA, tau: Optional[float] = _TAU,
        face_size: Optional[int] = _FACE_SIZE, candidates: Optional[str] = _CANDIDATES,
        out: Optional[Path] = _OUT, as_json: bool = _JSON, scores: bool = _SCORES, no_ingest: bool = _NO_INGEST,
        cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE, quiet: bool = _QUIET):
    """Select views as `select` does, then answer the question from them with a VLM."""
    import json as json_lib

    from .answer import Prompt, load_answerer

    vlm = load_answerer(answerer, prompt=Prompt.from_file(prompt) if prompt else None, base_url=base_url,
                        device=device)
    config, ep, result, pixels = _select(episode, question, method, model, k, gamma, tau, face_size, candidates,
                                         cache, device, quiet, as_json, no_ingest, materialize=True)
    reply = vlm.answer(result.question, pixels)
    result.seconds["answer"] = reply.seconds
    extra = {"answer": reply.text, "answerer": vlm.spec, "prompt_tokens": reply.prompt_tokens,
             "completion_tokens": reply.completion_tokens}
    report = _report(out, config, ep, result, pixels, extra) if out else None
    if as_json:
        typer.echo(json_lib.dumps({**result.to_json(candidates=scores), **extra}))
        return
    _print_selection(result)
    Console().print(f"[bold]answer[/] ({vlm.spec}, {reply.seconds:.2f} s): {reply.text}", highlight=False)
    if report:
        typer.echo(f"report: {report}")


def _print_selection(result) -> None:
    from rich.table import Table

    table = Table(title=f"{result.method}: {result.question}", title_justify="left")
    for column in ("#", "view", "frame", "face", "score", "probability"):
        table.add_column(column, justify="right" if column in ("#", "frame", "score", "probability") else "left")
    for rank, row in enumerate(result.to_json()["selected"], 1):
        fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
        table.add_row(str(rank), row["view"], str(row["frame"]), row["face"] or "-", fmt(row["score"]),
                      fmt(row["probability"]))
    console = Console()
    console.print(table)
    console.print(f"fallback: {result.selection.fallback or 'none'}", highlight=False)


def _openai_model(spec: str, role: str) -> str:
    """The model name of an `openai:<model>` spec; judges and labellers must be served over that protocol."""
    from .models.spec import SpecError

    backend, _, name = spec.partition(":")
    if backend != "openai" or not name:
        raise SpecError(f"{role} spec {spec!r}: expected openai:<model>")
    return name


eval_app = typer.Typer(no_args_is_help=True, help="OpenEQA evaluation: run, judge, report.")
app.add_typer(eval_app, name="eval")


def _int_list(text: str) -> list[int]:
    """"5", "1,3,5" or "1-10"."""
    out: list[int] = []
    for part in text.split(","):
        a, dash, b = part.strip().partition("-")
        if not a.isdigit() or (dash and not b.isdigit()):
            raise ValueError(f"expected K values like 5, 1,3,5 or 1-10, got {text!r}")
        out += list(range(int(a), int(b) + 1)) if dash else [int(a)]
    return sorted(set(out))


def _shard(text: str) -> tuple[int, int]:
    i, slash, n = text.partition("/")
    if not (slash and i.isdigit() and n.isdigit()):
        raise ValueError(f"--shard takes i/n (e.g. 0/4), got {text!r}")
    return int(i), int(n)


@eval_app.command("run")
@user_errors
def eval_run(
    frames_root: Path = typer.Option(..., help="Folder holding the episodes as OpenEQA lays them out "
                                               "(hm3d-v0/<episode>/NNNNN-rgb.png ...)."),
    answerer: str = typer.Option(..., "--answerer", "-a", help="hf:..., openai:... or blind:..."),
    out: Path = typer.Option(..., "--out", "-o", help="Predictions JSONL (appended to; re-running resumes)."),
    method: list[str] = typer.Option(["ours"], "--method", help="Preset or variant (ours:tau=0.9); repeatable."),
    ks: str = typer.Option("5", "--k", help="K values: 5, 1,3,5 or 1-10."),
    setting: list[str] = typer.Option(["original"], "--setting", help="original and/or no-rotation; repeatable."),
    source: str = typer.Option("hm3d", help="hm3d, scannet or all."),
    subset: Optional[str] = typer.Option(None, help="a-eqa: the 184-question subset."),
    questions: Optional[Path] = typer.Option(None, help="Another question file in OpenEQA's schema."),
    limit: Optional[int] = typer.Option(None, help="Only the first N questions (a trial run)."),
    shard: str = typer.Option("0/1", help="i/n: this machine's share of the episodes."),
    strict: bool = typer.Option(False, "--strict", help="Fail on a missing episode instead of skipping it."),
    base_url: Optional[str] = typer.Option(None, help="openai: server URL."),
    cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE,
    engine: str = typer.Option("local", "--engine", help="local, or ray: episodes are spread over actors holding "
                                                         "the relevance models; answers stay here."),
    ray_address: Optional[str] = _RAY_ADDRESS, actors: int = _ACTORS, quiet: bool = _QUIET,
):
    """Run methods x K x settings over OpenEQA questions, appending predictions as they come."""
    from .answer import load_answerer
    from .evaluation.openeqa import load_questions
    from .evaluation.runs import run_evaluation

    _ray_options(engine, ray_address, actors)
    qs = load_questions(source, subset, questions)[:limit]
    runner = None
    if engine == "ray":
        from .engines.ray_engine import RayEngine, connect

        connect(ray_address)  # an unreachable cluster fails here, before any model loads
        runner = RayEngine(device=device, actors=actors, address=ray_address)
    vlm = load_answerer(answerer, base_url=base_url, device=device)
    summary = run_evaluation(qs, method, _int_list(ks), setting, frames_root, vlm, out, _shard(shard), strict,
                             cache, device, show_progress=not quiet and sys.stderr.isatty(),
                             report=lambda m: err.print(f"[yellow]{m}[/]", highlight=False), engine=runner)
    missing = sum(summary.missing_episodes.values())
    typer.echo(f"{summary.written} predictions written, {summary.skipped} already done, "
               f"{len(summary.missing_episodes)} episodes missing ({missing} questions): {out}")


@eval_app.command("judge")
@user_errors
def eval_judge(
    predictions: list[Path] = typer.Argument(..., help="Prediction JSONL files (shards are merged)."),
    judge: str = typer.Option(..., help="openai:<model>, e.g. openai:gpt-4-turbo-2024-04-09."),
    out: Path = typer.Option(..., "--out", "-o", help="Judged JSONL."),
    base_url: Optional[str] = typer.Option(None, help="Judge server URL [default: $OPENAI_BASE_URL]."),
    judge_cache: Optional[Path] = typer.Option(None, "--cache", help="Judgement cache JSONL [default: beside --out]."),
    retries: int = typer.Option(2, help="Asks again this often for an unusable reply."),
    openeqa_truncation: bool = typer.Option(False, "--openeqa-truncation", help="Cut predictions after their last "
                                            "period before judging, as OpenEQA's reference code does."),
    quiet: bool = _QUIET,
):
    """Mark every prediction with LLM-Match."""
    import json as json_lib

    from .evaluation.judge import LLMMatchJudge, judge_predictions
    from .evaluation.runs import read_predictions

    model_name = _openai_model(judge, "judge")
    records = read_predictions(predictions)
    llm = LLMMatchJudge(model_name, base_url=base_url, cache=judge_cache or out.with_suffix(".cache.jsonl"),
                        retries=retries, openeqa_truncation=openeqa_truncation)
    counts = judge_predictions(records, llm, out, show_progress=not quiet and sys.stderr.isatty())
    manifests = [json_lib.loads(Path(f"{p}.run.json").read_text()) for p in predictions
                 if Path(f"{p}.run.json").exists()]
    Path(f"{out}.run.json").write_text(json_lib.dumps(manifests))
    typer.echo(f"{counts['judged']} judged ({counts['cached']} from the cache), {counts['failed']} failures: {out}")


@eval_app.command("report")
@user_errors
def eval_report(
    judged: list[Path] = typer.Argument(..., help="Judged JSONL files."),
    out: Path = typer.Option(Path("runs/report"), "--out", "-o", help="Folder for the tables and the figure."),
    k: int = typer.Option(5, "--k", help="K of Tables 4, S3 and S4."),
):
    """Tables 2, 3, 4, S3, S4 (Markdown and CSV) and LLM-Match against K."""
    from .evaluation.runs import read_predictions
    from .evaluation.tables import write_report

    manifests = [Path(f"{p}.run.json") for p in judged if Path(f"{p}.run.json").exists()]
    summary = write_report(read_predictions(judged), out, k, manifests)
    typer.echo(summary["tables"]["table2"].markdown())
    typer.echo(f"{summary['predictions']} predictions, {summary['missing']} missing (counted as 0, listed in "
               f"{out / 'missing.txt'}), {summary['judge_failures']} judge failures; tables in {out}")


train_app = typer.Typer(no_args_is_help=True, help="Fine-tune BLIP-2 ITM on VQAv2 (filter, run).")
app.add_typer(train_app, name="train")
_DATA = typer.Option(..., "--data", help="Folder with the VQAv2 question and annotation files.")
_SPLIT = typer.Option("train", help="VQAv2 split.")
_IMAGES = typer.Option(None, help="COCO image folder [default: DATA/<split>2014].")


@train_app.command("filter")
@user_errors
def train_filter(
    data: Path = _DATA, split: str = _SPLIT, images: Optional[Path] = _IMAGES,
    judge: str = typer.Option(..., help="openai:<model> that labels questions SPECIFIC or GENERIC."),
    base_url: Optional[str] = typer.Option(None, help="Its server URL [default: $OPENAI_BASE_URL]."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder: labels cache, GENERIC list, filtered pairs."),
    verified: Optional[Path] = typer.Option(None, help="The verified GENERIC list: write the training pairs."),
    batch_size: int = typer.Option(50, help="Questions per request."),
    quiet: bool = _QUIET,
):
    """Label VQAv2 questions with an LLM; with --verified, drop the GENERIC ones from the training pairs."""
    import json as json_lib

    from .answer.openai_api import OpenAIAnswerer
    from .training.question_filter import apply_verified, classify, read_verified, write_generic
    from .training.vqav2 import load_pairs

    pairs = load_pairs(data, split, images)
    out.mkdir(parents=True, exist_ok=True)
    if verified:
        kept = apply_verified(pairs, read_verified(verified))
        with (out / "train_pairs.jsonl").open("w") as f:
            for p in kept:
                f.write(json_lib.dumps({"image": str(p.image), "question": p.question}) + "\n")
        typer.echo(f"{len(pairs)} pairs in, {len(kept)} out: {out / 'train_pairs.jsonl'}")
        return
    llm = OpenAIAnswerer(_openai_model(judge, "labeller"), base_url=base_url)
    labels = classify([p.question for p in pairs], llm,
                      out / "question_labels.jsonl", batch_size, show_progress=not quiet and sys.stderr.isatty())
    n_generic = write_generic(labels, out / "generic_questions.txt")
    typer.echo(f"{len(pairs)} pairs, {len(labels)} distinct questions: {n_generic} GENERIC, listed in "
               f"{out / 'generic_questions.txt'} for you to verify; then rerun with --verified FILE")


@train_app.command("run")
@user_errors
def train_run(
    data: Path = _DATA, split: str = _SPLIT, images: Optional[Path] = _IMAGES,
    pairs: Optional[Path] = typer.Option(None, help="Filtered pairs (train_pairs.jsonl of `train filter`)."),
    base: str = typer.Option("Salesforce/blip2-itm-vit-g-coco", help="Base checkpoint (hub id or folder)."),
    out: Path = typer.Option(..., "--out", "-o", help="Output folder: metrics, checkpoints, adapter."),
    epochs: int = typer.Option(10), lr: float = typer.Option(1e-4), batch_size: int = typer.Option(16),
    grad_accum: int = typer.Option(1), qformer_chunk: int = typer.Option(64, help="Pairs per Q-Former pass."),
    checkpoint_every: int = typer.Option(500), max_steps: Optional[int] = typer.Option(None),
    val_fraction: float = typer.Option(0.05), seed: int = typer.Option(1234),
    device: Optional[str] = _DEVICE, quiet: bool = _QUIET,
):
    """Fine-tune with LoRA and the supervised contrastive ITM loss; resumes from the newest checkpoint."""
    import json as json_lib

    from .training.trainer import Example, TrainConfig, Trainer
    from .training.vqav2 import load_pairs

    if pairs:
        examples = [Example(Path(r["image"]), r["question"]) for r in
                    map(json_lib.loads, pairs.read_text().splitlines())]
    else:
        examples = [Example(p.image, p.question) for p in load_pairs(data, split, images)]
    config = TrainConfig(base=base, epochs=epochs, lr=lr, batch_size=batch_size, grad_accum=grad_accum,
                         qformer_chunk=qformer_chunk, checkpoint_every=checkpoint_every, max_steps=max_steps,
                         val_fraction=val_fraction, seed=seed)
    adapter = Trainer(config, examples, out, device, show_progress=not quiet and sys.stderr.isatty()).fit()
    typer.echo(f"adapter: {adapter}  (use it as --model blip2:{base}+{adapter})")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
