"""`omnieqa select` and `omnieqa ask`: the K views of an episode that best answer a question, and the answer."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from ..config.parts import (AnswererPart, MethodPart, ProjectionPart, RecordingPart, RelevancePart, RunPart)
from .app import app, chosen_methods, err, show_progress, user_errors
from .options import one, pick, required, takes

EPISODE = typer.Argument(..., help="Episode folder (frames in time order, or an OpenEQA episode), a video file or a "
                                   "ROS bag.")
_QUESTION = typer.Argument(..., help="The question about the episode.")
# what select and ask take besides the answerer
_SELECTION = dict(method=pick(MethodPart), relevance=pick(RelevancePart), projection=pick(ProjectionPart),
                  run=pick(RunPart), recording=pick(RecordingPart))


def _pipeline(episode: Path, method: MethodPart, relevance: RelevancePart, projection: ProjectionPart,
              run: RunPart, recording: RecordingPart):
    """The shared set-up of `select` and `ask`, every setting checked before any model loads: (episode, pipeline)."""
    import warnings

    from ..checks import check_folder
    from ..episode import load_episode
    from ..models import parse_spec
    from ..pipeline import Pipeline

    one(method.method, "--method")
    [config] = chosen_methods(method, model=relevance.model, k=one(method.k, "--k"), gamma=method.gamma,
                              tau=method.tau, refine=method.refine, shortlist=method.shortlist,
                              face_size=projection.face_size,
                              candidates=projection.candidates, interpolation=projection.interpolation)
    if config.model is not None:
        parse_spec(config.model)
    if run.out is not None:
        check_folder(run.out, "the report folder")
    budget = relevance.budget()
    ep = load_episode(episode, recording=recording.options(), cache_dir=run.cache)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipeline = Pipeline(config, device=run.device, cache_dir=run.cache, keep=relevance.keep, budget=budget,
                            show_progress=show_progress(run.quiet) and not run.as_json, require_memory=run.no_ingest)
    pipeline.settings(ep)  # checks the face size against the frames
    for warning in caught:
        err.print(f"[yellow]warning:[/] {warning.message}", highlight=False)
    return ep, pipeline


def _report(out, ep, result, pixels, extra=None):
    from ..report import write_selection_report

    return write_selection_report(out, ep, result, pixels, extra)


@app.command()
@user_errors
@takes(**_SELECTION)
def select(episode: Path = EPISODE, question: str = _QUESTION, *, method: MethodPart, relevance: RelevancePart,
           projection: ProjectionPart, run: RunPart, recording: RecordingPart):
    """Choose the K views of an episode that best answer a question, and show why (--out: a folder for
    selection.json, the views and report.html)."""
    import json as json_lib

    ep, pipeline = _pipeline(episode, method, relevance, projection, run, recording)
    result = pipeline.select(ep, question)
    pixels = pipeline.materialize(ep, result) if run.out else None
    report = _report(run.out, ep, result, pixels) if run.out else None
    if run.as_json:
        typer.echo(json_lib.dumps(result.to_json(candidates=run.scores)))
        return
    _print_selection(result)
    if report:
        typer.echo(f"report: {report}")


@app.command()
@user_errors
@takes(**_SELECTION, answering=pick(AnswererPart))
def ask(episode: Path = EPISODE, question: str = _QUESTION, *, method: MethodPart, relevance: RelevancePart,
        projection: ProjectionPart, run: RunPart, recording: RecordingPart, answering: AnswererPart):
    """Select views as `select` does, then answer the question from them with a VLM (--answerer)."""
    import json as json_lib

    from ..answer import Prompt, load_answerer
    from ..answer.spec import check_answerer_spec, check_reachable

    answerer = required(answering.answerer, "--answerer")
    check_answerer_spec(answerer)
    template = Prompt.from_file(answering.prompt) if answering.prompt else None
    ep, pipeline = _pipeline(episode, method, relevance, projection, run, recording)
    check_reachable(answerer, answering.base_url)  # seconds, before the models load and the episode is ingested
    vlm = load_answerer(answerer, prompt=template, base_url=answering.base_url, device=run.device)
    result = pipeline.select(ep, question)
    pixels = pipeline.materialize(ep, result)
    reply = vlm.answer(result.question, pixels)
    result.seconds["answer"] = reply.seconds
    extra = {"answer": reply.text, "answerer": vlm.spec, "prompt_tokens": reply.prompt_tokens,
             "completion_tokens": reply.completion_tokens}
    report = _report(run.out, ep, result, pixels, extra) if run.out else None
    if run.as_json:
        typer.echo(json_lib.dumps({**result.to_json(candidates=run.scores), **extra}))
        return
    _print_selection(result)
    Console().print(f"[bold]answer[/] ({vlm.spec}, {reply.seconds:.2f} s): {reply.text}", highlight=False)
    if report:
        typer.echo(f"report: {report}")


def _print_selection(result) -> None:
    from rich.table import Table

    rows = result.to_json()["selected"]
    refined = result.refined is not None
    table = Table(title=f"{result.method}: {result.question}", title_justify="left")
    columns = ("#", "view", "yaw", "pitch", "fov", *(("refined from",) if refined else ()), "score", "probability")
    for column in columns:
        left = column in ("view", "refined from")
        table.add_column(column, justify="left" if left else "right", no_wrap=left)
    fmt = lambda v: "-" if v is None else f"{v:.4f}"  # noqa: E731
    angle = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731
    for rank, row in enumerate(rows, 1):
        table.add_row(str(rank), row["view"], angle(row["yaw_deg"]), angle(row["pitch_deg"]),
                      angle(row["fov_deg"]), *((row["refined_from"],) if refined else ()), fmt(row["score"]),
                      fmt(row["probability"]))
    console = Console()
    console.print(table)
    console.print(f"fallback: {result.selection.fallback or 'none'}", highlight=False)
