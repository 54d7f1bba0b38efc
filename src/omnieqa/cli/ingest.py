"""`omnieqa ingest`, `project` and `inspect`: episodes and recordings into candidate views and memories."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from ..config.method import MethodConfig
from ..config.parts import EnginePart, IngestPart, ProjectionPart, RecordingPart, RelevancePart, RunPart
from ..errors import resumable
from .app import app, check_engine, show_progress, user_errors
from .options import pick, takes


def _without_method(projection: ProjectionPart, name: str):
    """A projection setting of a command that takes no method: the value given, else MethodConfig's default."""
    value = getattr(projection, name)
    return MethodConfig.model_fields[name].default if value is None else value


@app.command()
@user_errors
@resumable()
@takes(ingesting=pick(IngestPart), projection=pick(ProjectionPart), relevance=pick(RelevancePart),
       run=pick(RunPart, "out", "cache", "device", "quiet"), engine=pick(EnginePart, "engine", "ray_address", "actors"),
       recording=pick(RecordingPart))
def ingest(
    episodes: Optional[list[Path]] = typer.Argument(None, help="Episode folders (frames in time order, or OpenEQA "
                                                               "episodes), video files or ROS bags."),
    *, ingesting: IngestPart, projection: ProjectionPart, relevance: RelevancePart, run: RunPart,
    engine: EnginePart, recording: RecordingPart,
):
    """Project every frame of the episodes to their candidate views (cube faces by default), build their memories
    with --model, write contact sheets (--out: with several episodes, one subfolder each)."""
    from ..episode import load_episode
    from ..ingest import check_ingest, find_episodes, ingest_many

    check_engine(engine)
    root = ingesting.episodes_root
    folders = list(episodes or []) + (find_episodes(root) if root else [])
    if not folders:
        raise typer.BadParameter("give at least one EPISODE folder or --episodes-root")
    out = run.out or Path("runs/ingest")
    options = recording.options()
    loaded = [load_episode(f, recording=options, cache_dir=run.cache) for f in folders]
    candidates, interpolation = (_without_method(projection, n) for n in ("candidates", "interpolation"))
    # with Ray, --device is the actors' device: the cluster's, checked there
    check_ingest(loaded, out, projection.face_size, interpolation, relevance.keep,
                 None if engine.engine == "ray" else run.device, relevance.model, run.cache, candidates)
    model, runner = _runner(relevance.model, run.device, engine)
    results, report = ingest_many(loaded, out, model, runner, root, projection.face_size, ingesting.no_rotation,
                                  interpolation, run.cache, relevance.keep, show_progress=show_progress(run.quiet),
                                  candidates=candidates, save_faces=ingesting.save_faces)
    for line in _ingest_lines(results, report, engine.engine):
        typer.echo(line)


def _runner(model: str | None, device: str | None, engine: EnginePart):
    """(relevance model or its description, engine) that build the memories; (None, None) without a model."""
    if model is None:
        return None, None
    from ..engines import default_batch_frames
    from ..models import load_model

    if engine.engine == "ray":
        from ..engines.ray_engine import RayEngine, connect

        connect(engine.ray_address)  # an unreachable cluster fails here, before any model loads
        runner = RayEngine(model, device, actors=engine.actors, address=engine.ray_address)
        runner.batch_frames = default_batch_frames(runner.resolve_device())
        return runner.describe_model(), runner  # loaded on the cluster, on the actors' device: the memory keys
    from ..engines.local import LocalEngine

    relevance = load_model(model, device=device)
    return relevance, LocalEngine(relevance, default_batch_frames(device))


def _ingest_lines(results, report, engine: str) -> list[str]:
    """What `ingest` prints: the model's encoding time (of all episodes, once), then per episode its counts and
    the time of its own outputs (projection and contact sheet, the encoding not counted again) and files."""
    from ..errors import counted

    lines = []
    if report is not None:
        lines.append(f"encoded {counted(report.frames, 'frame')} with the model in {report.seconds:.2f} s "
                     f"({report.frames_per_second:.1f} frames/s, {engine} engine)")
    for result in results:
        lines.append(f"{result.episode}: {counted(result.frames, 'frame')} -> {counted(result.views, 'view')} of "
                     f"{result.face_size}px; projection and contact sheet in {result.seconds:.2f} s")
        if result.memory:
            lines.append(f"memory: {result.memory} ({result.memory_bytes / 1e6:.1f} MB)")
        lines.append(f"contact sheet: {result.contact_sheet}")
    return lines


@app.command()
@user_errors
@takes(projection=pick(ProjectionPart, "face_size", "interpolation"), run=pick(RunPart, "out"))
def project(image: Path = typer.Argument(..., help="An equirectangular (2:1) image."), *,
            projection: ProjectionPart, run: RunPart):
    """Write the six cube faces of one panorama as PNG files (--out: their folder, runs/project by default)."""
    from ..checks import check_face_size, check_folder
    from ..episode import Frame
    from ..images import image_size, write_image
    from ..projection.maps import check_interpolation
    from ..views import frame_faces

    out = run.out or Path("runs/project")
    width = image_size(image)[0]
    check_face_size(projection.face_size, width)
    interpolation = _without_method(projection, "interpolation")
    check_interpolation(interpolation)
    check_folder(out, "the output folder")
    size = projection.face_size or max(1, width // 4)
    faces = frame_faces(Frame(0, image), size, interpolation)
    for name, pixels in faces.items():
        typer.echo(write_image(out / f"{image.stem}_{name}.png", pixels))


@app.command()
@user_errors
@takes(run=pick(RunPart, "as_json"), recording=pick(RecordingPart))
def inspect(path: Path = typer.Argument(..., metavar="RECORDING", help="A video file or a ROS bag."), *,
            run: RunPart, recording: RecordingPart):
    """What a recording holds (a video's streams, size, duration and fps; a bag's topics with types, counts and
    rates) and the frames an episode would take from it, with their timestamps and poses. Writes nothing."""
    import json as json_lib

    from ..recordings import describe_recording

    notes: list[str] = []
    info = describe_recording(path, recording.options(), notes.append)
    if run.as_json:
        typer.echo(json_lib.dumps({**info, "notes": notes}))
        return
    _print_recording(info, notes)


def _print_recording(info: dict, notes: list[str]) -> None:
    from rich.table import Table

    console = Console()
    duration = f"{info['duration_s']:.3f} s" if info.get("duration_s") is not None else "unknown"
    console.print(f"[bold]{info['path']}[/]: {info['kind']}, {duration}", highlight=False)
    if info["kind"] == "video":
        console.print(f"format {info['format']}, spherical projection: {info['projection']}", highlight=False)
        for stream in info["streams"]:
            shape = (f" {stream['width']}x{stream['height']}, {stream['fps']} fps, {stream['frames']} frames"
                     if stream["type"] == "video" else "")
            console.print(f"  stream {stream['index']}: {stream['type']} {stream['codec']}{shape}", highlight=False)
    else:
        topics = Table("topic", "type", "messages", "rate (Hz)")
        for topic in info["topics"]:
            rate = f"{topic['rate_hz']:.2f}" if topic.get("rate_hz") is not None else "-"
            topics.add_row(topic["name"], topic["type"], str(topic["count"]), rate)
        console.print(topics)
    size = "x".join(map(str, info["frame_size"] or ()))
    frames = Table("frame", "timestamp (s)", "position (m)",
                   title=f"{len(info['frames'])} frames at {info['options']['fps']} fps, {size}")
    for frame in info["frames"]:
        pose = frame["pose"]
        where = "no pose" if pose is None else f"{pose[3]:.3f}, {pose[7]:.3f}, {pose[11]:.3f}"
        frames.add_row(str(frame["index"]), f"{frame['timestamp']:.3f}", where)
    console.print(frames)
    for note in notes:
        console.print(f"[yellow]note:[/] {note}", highlight=False)
