"""`omnieqa eval run`, `judge` and `report`: OpenEQA predictions, their LLM-Match marks, and the tables."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config.parts import (AnswererPart, EnginePart, EvalPart, JudgePart, MethodPart, ProjectionPart, RecordingPart,
                            RelevancePart, RunPart)
from ..errors import resumable
from .app import (app, check_engine, chosen_methods, existing_files, openai_model, parse_shard, show_progress,
                  user_errors, warn)
from .options import one, pick, required, takes

eval_app = typer.Typer(no_args_is_help=True, help="OpenEQA evaluation: run, judge, report.")
app.add_typer(eval_app, name="eval")


@eval_app.command("run")
@user_errors
@resumable()
@takes(evaluation=pick(EvalPart), method=pick(MethodPart, "method", "config", "k"),
       answering=pick(AnswererPart, "answerer", "base_url"), projection=pick(ProjectionPart, "interpolation"),
       relevance=pick(RelevancePart, "keep", "ram_budget", "device_budget"),
       run=pick(RunPart, "out", "cache", "device", "quiet"),
       engine=pick(EnginePart), recording=pick(RecordingPart))
def eval_run(*, evaluation: EvalPart, method: MethodPart, answering: AnswererPart, projection: ProjectionPart,
             relevance: RelevancePart, run: RunPart, engine: EnginePart, recording: RecordingPart):
    """Run methods x K x settings over OpenEQA questions, appending predictions as they come to --out, a JSONL
    file (re-running resumes)."""
    from ..answer import load_answerer
    from ..answer.spec import check_answerer_spec
    from ..checks import check_at_least, check_choice
    from ..evaluation.openeqa import load_questions
    from ..evaluation.runs import check_run, run_evaluation

    answerer, out = required(answering.answerer, "--answerer"), required(run.out, "--out")
    check_choice(evaluation.source, ("hm3d", "scannet", "all"), "--source")
    check_at_least(evaluation.limit, 1, "--limit")
    check_answerer_spec(answerer)
    check_engine(engine)
    budget = relevance.budget()
    sampling = recording.options()
    qs = load_questions(evaluation.source, evaluation.subset, evaluation.questions)[:evaluation.limit]
    k_values, share, device = list(method.k or (5,)), parse_shard(engine.shard), run.device
    methods = chosen_methods(method)
    args = (qs, methods, k_values, evaluation.setting, evaluation.frames_root)
    check_run(*args, out, share, run.cache, None if engine.engine == "ray" else device,  # before any model loads
              relevance.keep, projection.interpolation, answerer)
    runner = _ray_runner(engine, device) if engine.engine == "ray" else None
    vlm = load_answerer(answerer, base_url=answering.base_url, device=device)
    summary = run_evaluation(*args, vlm, out, share, evaluation.strict, run.cache, device,
                             show_progress=show_progress(run.quiet), keep=relevance.keep, budget=budget,
                             interpolation=projection.interpolation, engine=runner, report=warn,
                             recording=sampling)
    missing = sum(summary.missing_episodes.values())
    typer.echo(f"{summary.written} predictions written, {summary.skipped} already done, "
               f"{len(summary.missing_episodes)} episodes missing ({missing} questions): {out}")


def _ray_runner(engine: EnginePart, device: str | None):
    """The Ray engine of an evaluation, its cluster reached and its actors' device checked there."""
    from ..engines.ray_engine import RayEngine, connect

    connect(engine.ray_address)  # an unreachable cluster fails here, before any model loads
    runner = RayEngine(device=device, actors=engine.actors, address=engine.ray_address)
    runner.resolve_device()  # the actors' device, which the cluster must have
    return runner


@eval_app.command("judge")
@user_errors
@resumable()
@takes(judging=pick(JudgePart), answering=pick(AnswererPart, "base_url"), run=pick(RunPart, "out", "quiet"))
def eval_judge(predictions: list[Path] = typer.Argument(..., help="Prediction JSONL files (shards are merged)."), *,
               judging: JudgePart, answering: AnswererPart, run: RunPart):
    """Mark every prediction with LLM-Match (--out: the judged JSONL)."""
    import json as json_lib

    from ..checks import check_at_least, check_output_file
    from ..evaluation.judge import LLMMatchJudge, judge_predictions
    from ..evaluation.runs import read_predictions
    from ..store import write_json

    out = required(run.out, "--out")
    model_name = openai_model(judging.judge, "judge")
    check_at_least(judging.retries, 0, "--retries")
    check_output_file(out, "the judged file (--out)")
    existing_files(predictions)
    records = read_predictions(predictions)
    llm = LLMMatchJudge(model_name, base_url=answering.base_url,
                        cache=judging.judge_cache or out.with_suffix(".cache.jsonl"), retries=judging.retries,
                        openeqa_truncation=judging.openeqa_truncation, strict_marks=judging.strict_marks)
    counts = judge_predictions(records, llm, out, show_progress=show_progress(run.quiet))
    manifests = [json_lib.loads(Path(f"{p}.run.json").read_text()) for p in predictions
                 if Path(f"{p}.run.json").exists()]
    write_json(Path(f"{out}.run.json"), manifests)
    typer.echo(f"{counts['judged']} judged ({counts['cached']} from the cache), {counts['failed']} failures: {out}")


@eval_app.command("report")
@user_errors
@takes(method=pick(MethodPart, "k"), run=pick(RunPart, "out"))
def eval_report(judged: list[Path] = typer.Argument(..., help="Judged JSONL files."), *, method: MethodPart,
                run: RunPart):
    """Tables 2, 3, 4, S3, S4 (Markdown and CSV; their K: -k) and LLM-Match against K, written to --out."""
    from ..checks import check_at_least, check_folder
    from ..config import MethodConfig
    from ..evaluation.runs import read_predictions
    from ..evaluation.tables import write_report

    out = run.out or Path("runs/report")
    k = one(method.k, "--k", MethodConfig.model_fields["k"].default)
    check_at_least(k, 1, "--k")
    check_folder(out, "the report folder (--out)")
    existing_files(judged)
    manifests = [Path(f"{p}.run.json") for p in judged if Path(f"{p}.run.json").exists()]
    summary = write_report(read_predictions(judged), out, k, manifests)
    typer.echo(summary["tables"]["table2"].markdown())
    typer.echo(f"{summary['predictions']} predictions, {summary['missing']} missing (counted as 0, listed in "
               f"{out / 'missing.txt'}), {summary['judge_failures']} judge failures; tables in {out}")
