"""`omnieqa serve` (the HTTP memory service) and `omnieqa models` (what can be named where a spec is taken)."""

from __future__ import annotations

import typer

from ..config.parts import AnswererPart, MethodPart, ProjectionPart, RelevancePart, RunPart, ServePart
from .app import app, chosen_methods, err, user_errors
from .options import one, pick, takes

_SERVED_MODEL = "lite"  # the relevance model kept loaded without --model (RelevancePart.model's help says so)


@app.command()
@user_errors
@takes(serving=pick(ServePart), relevance=pick(RelevancePart, "model", "ram_budget", "device_budget"),
       method=pick(MethodPart, "method", "config"),
       answering=pick(AnswererPart, "answerer", "base_url"), projection=pick(ProjectionPart, "face_size"),
       run=pick(RunPart, "cache", "device"))
def serve(*, serving: ServePart, relevance: RelevancePart, method: MethodPart, answering: AnswererPart,
          projection: ProjectionPart, run: RunPart):
    """Serve episodes over HTTP: stream frames in, ask questions any time (API docs at /docs, a page at /; --method
    or --config: the default method of requests, --answerer: who answers /ask)."""
    from ..checks import check_at_least
    from ..service.auth import check_token

    check_token(serving.token, serving.host)  # before the banner and the imports of the serving stack
    check_at_least(serving.batch_frames, 1, "--batch-frames")
    budget = relevance.budget()
    own = chosen_methods(method)[0] if method.config is not None else None
    from ..store import default_cache_dir
    from ..service import ServeConfig, serve as run_server

    config = ServeConfig(model=relevance.model or _SERVED_MODEL, method=own.name if own else one(
                             method.method, "--method", "ours"), own_method=own, face_size=projection.face_size,
                         cache=run.cache or default_cache_dir(), data=tuple(serving.data or ()),
                         answerer=answering.answerer, base_url=answering.base_url, device=run.device,
                         batch_frames=serving.batch_frames, budget=budget)
    err.print(f"omnieqa serve: http://{serving.host}:{serving.port}/ (API docs at /docs), cache {config.cache}",
              highlight=False)
    run_server(config, serving.host, serving.port, serving.token, int(serving.max_upload_mb * (1 << 20)))


@app.command()
@user_errors
@takes(run=pick(RunPart, "as_json"))
def models(*, run: RunPart):
    """What each registered relevance model, selector, layout and answerer is called and what it needs."""
    import json

    from rich.console import Console
    from rich.table import Table

    from .. import registry  # imported here: the registries import the parts they list

    rows = registry.listing()
    if run.as_json:
        typer.echo(json.dumps(rows))
        return
    table = Table("kind", "name", "needs", "description")
    for row in rows:
        table.add_row(row["kind"], row["name"], row["needs"], row["description"])
    Console().print(table)
