"""The `omnieqa` command line."""

from __future__ import annotations

import contextlib
import functools
import os
import re
import sys
from pathlib import Path
from typing import Optional

import typer
import typer.core
from rich.console import Console
from rich.markup import escape

from .errors import OmniEQAError, ParameterError, resumable, resumes
from .presets import preset_names

_STATED_DEFAULT = re.compile(r"\[default: [^\]]+\]")


def _show_defaults(command) -> None:
    """Make every option of `command` and its subcommands show its default in --help: a "[default: ...]" written
    in the help text is kept visible (escaped, as Rich would read it as markup and drop it), an option without a
    value to show (None) gets "[default: none]", a flag "[default: on]" or "[default: off]"."""
    for sub in getattr(command, "commands", {}).values():
        _show_defaults(sub)
    for param in command.params:
        if not isinstance(param, typer.core.TyperOption) or param.required or param.hidden:
            continue
        text = param.help or ""
        if not _STATED_DEFAULT.search(text):
            if param.default is None:
                text = f"{text} [default: none]".strip()
            elif param.is_flag:  # a flag or an on/off pair: on or off, where click would name the pair's flag
                text = f"{text} [default: {'on' if param.default else 'off'}]".strip()
                param.show_default = False
            else:
                param.show_default = True
        param.help = escape(text) if getattr(command, "rich_markup_mode", None) == "rich" else text


# the exceptions typer raises for what it validates itself: click's, or (typer >= 0.24) those of its vendored copy
_click_errors = sys.modules[typer.BadParameter.__module__]
err = Console(stderr=True)


def _print_error(message: str) -> None:
    """One line on stderr: "error: MESSAGE" (the message's own line breaks and markup-like brackets kept out)."""
    err.print(f"[bold red]error:[/] {escape(' '.join(message.split()))}", highlight=False, soft_wrap=True)


@contextlib.contextmanager
def _one_line_errors():
    """Typer's own errors (a bad value, a missing argument, an unknown option or command) as one line and exit 2,
    like the project's; Ctrl-C exits 130 saying whether a rerun resumes (see `errors.resumable`)."""
    try:
        yield
    except _click_errors.ClickException as exc:
        if isinstance(exc, getattr(_click_errors, "NoArgsIsHelpError", ())):
            raise  # a group named alone: typer prints its help
        ctx = getattr(exc, "ctx", None)
        hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        _print_error(exc.format_message().rstrip(".") + hint)
        raise typer.Exit(code=2) from None
    except KeyboardInterrupt as exc:
        err.print("interrupted; rerun to resume" if resumes(exc) else "interrupted", highlight=False)
        raise typer.Exit(code=130) from None


class _App(typer.core.TyperGroup):
    """The app's command group, built by typer for every run: it applies `_show_defaults` to every command (so
    options added later show their defaults without extra work) and reports errors with `_one_line_errors` while
    parsing its own options and running a command (which parses the command's)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _show_defaults(self)

    def make_context(self, *args, **kwargs):
        with _one_line_errors():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx):
        with _one_line_errors():
            return super().invoke(ctx)


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_App,
                  help="Question-conditioned viewpoint selection from 360-degree episodes.")


@app.callback()
def _quiet_libraries() -> None:
    # transformers and huggingface_hub draw a bar for every checkpoint they load or fetch; ours already say what
    # is happening. Their switch is read when they are imported, which most commands never do (importing
    # transformers here cost a third of a warm `select`); a user's own setting wins.
    if "HF_HUB_DISABLE_PROGRESS_BARS" in os.environ:
        return
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    hf_logging = sys.modules.get("transformers.utils.logging")
    if hf_logging is not None:  # imported before this run (the app called in-process): its switch was read
        hf_logging.disable_progress_bar()


def user_errors(command):
    """Print a user's error (an OmniEQAError) on one line and exit with code 2 instead of a traceback; anything
    else is a bug and keeps its traceback. A command's --cache folder (its `cache` argument) holds everything it
    writes (`store.cache_scope`)."""

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        from .store import cache_scope

        try:
            with cache_scope(kwargs.get("cache")):
                return command(*args, **kwargs)
        except OmniEQAError as exc:
            _print_error(str(exc))
            raise typer.Exit(code=2) from None

    return wrapper


_ENGINE = typer.Option("local", "--engine", help="local (this process: decoding in threads ahead of the model) "
                                                 "or ray (a Ray cluster; pip install 'omnieqa[ray]').")
_RAY_ADDRESS = typer.Option(None, "--ray-address", help="With --engine ray: the cluster's head, host:port, "
                                                        "ray://host:port or auto [default: start a local Ray].")
_ACTORS = typer.Option(1, "--actors", help="With --engine ray: actors holding the model (one GPU each on "
                                           "GPU nodes).")


# how a recording (a video file or a ROS bag) becomes an episode: shared by every command that takes one
_FPS = typer.Option(1.0, "--fps", help="Recordings: frames taken per second of recording time (the frame on screen "
                                       "at t = 0, 1/F, 2/F, ...).")
_STEREO = typer.Option("mono", "--stereo", help="Videos: mono (2:1), or top-bottom (a 1:1 stereo video: the top eye).")
_TOPIC = typer.Option(None, "--topic", help="Bags: the image topic [default: the bag's only one].")
_WORLD_FRAME = typer.Option(None, "--world-frame", help="Bags: the tf world frame of the poses [default: map, else "
                                                        "odom].")
_POSE_TOPIC = typer.Option(None, "--pose-topic", help="Bags: poses from this nav_msgs/Odometry or "
                                                      "geometry_msgs/PoseStamped topic instead of /tf.")


def _recording(fps: float, stereo: str, topic: Optional[str], world_frame: Optional[str],
               pose_topic: Optional[str]):
    """The RecordingOptions of the shared recording options."""
    from .recordings import RecordingOptions

    return RecordingOptions(fps=fps, stereo=stereo, topic=topic, world_frame=world_frame, pose_topic=pose_topic)


def _ray_options(engine: str, ray_address: Optional[str], actors: int) -> None:
    from .engines import EngineError, check_engine

    check_engine(engine)
    if engine != "ray" and (ray_address is not None or actors != 1):
        raise EngineError("--ray-address and --actors apply only with --engine ray")
    if actors < 1:
        raise EngineError(f"--actors must be at least 1, got {actors}")


@app.command()
@user_errors
@resumable()
def ingest(
    episodes: Optional[list[Path]] = typer.Argument(None, help="Episode folders (frames in time order, or OpenEQA "
                                                               "episodes), video files or ROS bags."),
    episodes_root: Optional[Path] = typer.Option(None, "--episodes-root", help="Also ingest every episode folder "
                                                 "below this one (outputs in --out/<path below it>)."),
    out: Path = typer.Option(Path("runs/ingest"), "--out", "-o", help="Output folder (with several episodes: one "
                                                                      "subfolder each)."),
    face_size: Optional[int] = typer.Option(None, help="Cube face size in px [default: frame width / 4]."),
    candidates: str = typer.Option("cube", help="The candidate layout of the memory, the contact sheet and the "
                                                "saved faces: cube, ring:N, views:..., or a layout .json file (as "
                                                "`select --candidates`)."),
    no_rotation: bool = typer.Option(False, "--no-rotation", help="Drop frames turned in place (needs poses)."),
    interpolation: str = typer.Option("bilinear", help="nearest, bilinear or bicubic."),
    save_faces: bool = typer.Option(False, "--save-faces", help="Also write every candidate view as a PNG."),
    model: Optional[str] = typer.Option(None, "--model", "-m", help="Relevance model spec (blip2:<id or folder>"
                                        "[+<adapter>], clip:..., siglip:..., lite): build the episode's memory."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder: memories and all else omnieqa keeps "
                                         "[default: $OMNIEQA_CACHE or ~/.cache/omnieqa]."),
    keep: str = typer.Option("all", help="all, or embeddings: a disk budget that recomputes vision states on "
                                         "demand."),
    device: Optional[str] = typer.Option(None, help="cpu, cuda, cuda:1 ... [default: cuda when available]."),
    engine: str = _ENGINE, ray_address: Optional[str] = _RAY_ADDRESS, actors: int = _ACTORS,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    fps: float = _FPS, stereo: str = _STEREO, topic: Optional[str] = _TOPIC, world_frame: Optional[str] = _WORLD_FRAME,
    pose_topic: Optional[str] = _POSE_TOPIC,
):
    """Project every frame of the episodes to their candidate views (cube faces by default), build their memories
    with --model, write contact sheets."""
    from .episode import load_episode
    from .ingest import check_ingest, find_episodes, ingest_many

    _ray_options(engine, ray_address, actors)
    folders = list(episodes or []) + (find_episodes(episodes_root) if episodes_root else [])
    if not folders:
        raise typer.BadParameter("give at least one EPISODE folder or --episodes-root")
    recording = _recording(fps, stereo, topic, world_frame, pose_topic)
    loaded = [load_episode(f, recording=recording, cache_dir=cache) for f in folders]
    # with Ray, --device is the actors' device: the cluster's, checked there
    check_ingest(loaded, out, face_size, interpolation, keep,
                 None if engine == "ray" else device, model, cache, candidates)
    relevance = runner = None
    if model is not None:
        from .engines import default_batch_frames
        from .models import load_model

        if engine == "ray":
            from .engines.ray_engine import RayEngine, connect

            connect(ray_address)  # an unreachable cluster fails here, before any model loads
            runner = RayEngine(model, device, actors=actors, address=ray_address)
            runner.batch_frames = default_batch_frames(runner.resolve_device())
            relevance = runner.describe_model()  # loaded on the cluster, on the actors' device: the memory keys
        else:
            from .engines.local import LocalEngine

            relevance = load_model(model, device=device)
            runner = LocalEngine(relevance, default_batch_frames(device))
    results, report = ingest_many(loaded, out, relevance, runner, episodes_root, face_size, no_rotation,
                                  interpolation, cache, keep, show_progress=not quiet and sys.stderr.isatty(),
                                  candidates=candidates, save_faces=save_faces)
    for line in _ingest_lines(results, report, engine):
        typer.echo(line)


def _ingest_lines(results, report, engine: str) -> list[str]:
    """What `ingest` prints: the model's encoding time (of all episodes, once), then per episode its counts and
    the time of its own outputs (projection and contact sheet, the encoding not counted again) and files."""
    from .errors import counted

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
def project(
    image: Path = typer.Argument(..., help="An equirectangular (2:1) image."),
    out: Path = typer.Option(Path("runs/project"), "--out", "-o", help="Output folder."),
    face_size: Optional[int] = typer.Option(None, help="Cube face size in px [default: image width / 4]."),
    interpolation: str = typer.Option("bilinear", help="nearest, bilinear or bicubic."),
):
    """Write the six cube faces of one panorama as PNG files."""
    from .checks import check_face_size, check_folder
    from .episode import Frame
    from .images import image_size, write_image
    from .projection.maps import check_interpolation
    from .views import frame_faces

    width = image_size(image)[0]
    check_face_size(face_size, width)
    check_interpolation(interpolation)
    check_folder(out, "the output folder")
    size = face_size or max(1, width // 4)
    faces = frame_faces(Frame(0, image), size, interpolation)
    for name, pixels in faces.items():
        typer.echo(write_image(out / f"{image.stem}_{name}.png", pixels))


_EPISODE = typer.Argument(..., help="Episode folder (frames in time order, or an OpenEQA episode), a video file or a "
                                    "ROS bag.")
_QUESTION = typer.Argument(..., help="The question about the episode.")
_METHOD = typer.Option("ours", "--method", help=f"Preset ({', '.join(preset_names())}) or a variant of one: "
                                                "ours:tau=0.9,uniform=index (any method or selector setting).")
_MODEL = typer.Option(None, "--model", "-m", help="Relevance model spec, overriding the preset's: blip2:<id or "
                                                  "folder>[+<adapter>], clip:..., siglip:..., or lite: offline, int8 "
                                                  "on the CPU (ImageNet labels of EfficientNet-Lite0 matched to "
                                                  "the question by MiniLM): finds large furniture and fixtures, "
                                                  "misses small objects, colours and text (its recall: README, "
                                                  "'The offline lite model') [default: the preset's].")
_K = typer.Option(None, "-k", "--k", help="How many views [default: the preset's, 5].")
_GAMMA = typer.Option(None, help="DAGS threshold on the match probability, in [0, 1] (on the cosine for a model "
                                 "with no probability: a CLIP checkpoint with no fitted calibration; a method with "
                                 "threshold_on=score takes any value on its raw score) [default: the preset's].")
_TAU = typer.Option(None, help="DAGS similarity threshold, a cosine in [-1, 1] [default: the preset's].")
_FACE_SIZE = typer.Option(None, help="Cube face size in px [default: frame width / 4].")
_CANDIDATES = typer.Option(None, help="Candidate layout, overriding the preset's: cube, ring:N (N horizontal "
                                      "90-degree views and top and bottom), views:y45p0f90,... , a layout .json "
                                      "file, or frames (perspective episodes always use frames); part of the "
                                      "memory's key [default: the preset's, cube].")
_REFINE = typer.Option(None, "--refine/--no-refine", help="Refine each selected view's direction and field of view "
                                                         "towards the question (coarse to fine; preset "
                                                         "ours-refine) [default: the preset's].")
_INTERPOLATION = typer.Option(None, help="nearest, bilinear or bicubic, overriding the preset's; part of the "
                                         "memory's key, as in `ingest` [default: the preset's, bilinear].")
_KEEP = typer.Option("all", help="all, or embeddings: a disk budget that recomputes vision states on demand; part "
                                 "of the memory's key, as in `ingest`.")
_OUT = typer.Option(None, "--out", "-o", help="Write selection.json, the views and report.html.")
_JSON = typer.Option(False, "--json", help="Print exactly one JSON object to stdout.")
_SCORES = typer.Option(False, "--scores", help="With --json: include every candidate's scores.")
_NO_INGEST = typer.Option(False, "--no-ingest", help="Use only an existing memory; fail if there is none.")
_CACHE = typer.Option(None, "--cache", help="Cache folder: memories and all else omnieqa keeps [default: "
                                          "$OMNIEQA_CACHE or ~/.cache/omnieqa].")
_DEVICE = typer.Option(None, help="cpu, cuda, cuda:1 ... [default: cuda when available].")
_QUIET = typer.Option(False, "--quiet", "-q", help="No progress bars.")


def _base_url(text: str):
    """The --base-url option of every command that talks to an OpenAI-compatible server: it reads
    $OPENAI_BASE_URL, so one exported variable points them all at the same server."""
    return typer.Option(None, "--base-url", envvar="OPENAI_BASE_URL",
                        help=f"{text} [default: $OPENAI_BASE_URL, else https://api.openai.com/v1]")


def _pipeline(episode, method, model, k, gamma, tau, face_size, candidates, refine, interpolation, keep, cache,
              device, quiet, as_json, no_ingest, out, recording=None):
    """The shared set-up of `select` and `ask`, every setting checked before any model loads: (episode, pipeline)."""
    import warnings

    from .checks import check_folder
    from .config import load_method
    from .episode import load_episode
    from .models import parse_spec
    from .pipeline import Pipeline

    config = load_method(method).override(model=model, k=k, gamma=gamma, tau=tau, face_size=face_size,
                                          candidates=candidates, refine=refine, interpolation=interpolation)
    if config.model is not None:
        parse_spec(config.model)
    if out is not None:
        check_folder(out, "the report folder")
    ep = load_episode(episode, recording=recording, cache_dir=cache)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pipeline = Pipeline(config, device=device, cache_dir=cache, keep=keep, show_progress=not quiet
                            and not as_json and sys.stderr.isatty(), require_memory=no_ingest)
    pipeline.settings(ep)  # checks the face size against the frames
    for warning in caught:
        err.print(f"[yellow]warning:[/] {warning.message}", highlight=False)
    return ep, pipeline


def _report(out, ep, result, pixels, extra=None):
    from .report import write_selection_report

    return write_selection_report(out, ep, result, pixels, extra)


@app.command()
@user_errors
def select(episode: Path = _EPISODE, question: str = _QUESTION, method: str = _METHOD, model: Optional[str] = _MODEL,
           k: Optional[int] = _K, gamma: Optional[float] = _GAMMA, tau: Optional[float] = _TAU,
           face_size: Optional[int] = _FACE_SIZE, candidates: Optional[str] = _CANDIDATES,
           refine: Optional[bool] = _REFINE, interpolation: Optional[str] = _INTERPOLATION, keep: str = _KEEP,
           out: Optional[Path] = _OUT, as_json: bool = _JSON, scores: bool = _SCORES, no_ingest: bool = _NO_INGEST,
           cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE, quiet: bool = _QUIET,
           fps: float = _FPS, stereo: str = _STEREO, topic: Optional[str] = _TOPIC,
           world_frame: Optional[str] = _WORLD_FRAME, pose_topic: Optional[str] = _POSE_TOPIC):
    """Choose the K views of an episode that best answer a question, and show why."""
    import json as json_lib

    ep, pipeline = _pipeline(episode, method, model, k, gamma, tau, face_size, candidates, refine,
                             interpolation, keep, cache, device, quiet, as_json, no_ingest, out,
                             _recording(fps, stereo, topic, world_frame, pose_topic))
    result = pipeline.select(ep, question)
    pixels = pipeline.materialize(ep, result) if out else None
    report = _report(out, ep, result, pixels) if out else None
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
        base_url: Optional[str] = _base_url("openai: server URL; the key comes from $OPENAI_API_KEY."),
        prompt: Optional[Path] = typer.Option(None, help="Prompt template with {question} [default: OpenEQA's "
                                              "multi-frame prompt]."),
        k: Optional[int] = _K, gamma: Optional[float] = _GAMMA, tau: Optional[float] = _TAU,
        face_size: Optional[int] = _FACE_SIZE, candidates: Optional[str] = _CANDIDATES,
        refine: Optional[bool] = _REFINE, interpolation: Optional[str] = _INTERPOLATION, keep: str = _KEEP,
        out: Optional[Path] = _OUT, as_json: bool = _JSON, scores: bool = _SCORES, no_ingest: bool = _NO_INGEST,
        cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE, quiet: bool = _QUIET,
        fps: float = _FPS, stereo: str = _STEREO, topic: Optional[str] = _TOPIC,
        world_frame: Optional[str] = _WORLD_FRAME, pose_topic: Optional[str] = _POSE_TOPIC):
    """Select views as `select` does, then answer the question from them with a VLM."""
    import json as json_lib

    from .answer import Prompt, load_answerer
    from .answer.spec import check_answerer_spec, check_reachable

    check_answerer_spec(answerer)
    template = Prompt.from_file(prompt) if prompt else None
    ep, pipeline = _pipeline(episode, method, model, k, gamma, tau, face_size, candidates, refine,
                             interpolation, keep, cache, device, quiet, as_json, no_ingest, out,
                             _recording(fps, stereo, topic, world_frame, pose_topic))
    check_reachable(answerer, base_url)  # seconds, before the models load and the episode is ingested
    vlm = load_answerer(answerer, prompt=template, base_url=base_url, device=device)
    result = pipeline.select(ep, question)
    pixels = pipeline.materialize(ep, result)
    reply = vlm.answer(result.question, pixels)
    result.seconds["answer"] = reply.seconds
    extra = {"answer": reply.text, "answerer": vlm.spec, "prompt_tokens": reply.prompt_tokens,
             "completion_tokens": reply.completion_tokens}
    report = _report(out, ep, result, pixels, extra) if out else None
    if as_json:
        typer.echo(json_lib.dumps({**result.to_json(candidates=scores), **extra}))
        return
    _print_selection(result)
    Console().print(f"[bold]answer[/] ({vlm.spec}, {reply.seconds:.2f} s): {reply.text}", highlight=False)
    if report:
        typer.echo(f"report: {report}")


@app.command()
@user_errors
def inspect(recording: Path = typer.Argument(..., help="A video file or a ROS bag."), as_json: bool = _JSON,
            fps: float = _FPS, stereo: str = _STEREO, topic: Optional[str] = _TOPIC,
            world_frame: Optional[str] = _WORLD_FRAME, pose_topic: Optional[str] = _POSE_TOPIC):
    """What a recording holds (a video's streams, size, duration and fps; a bag's topics with types, counts and
    rates) and the frames an episode would take from it, with their timestamps and poses. Writes nothing."""
    import json as json_lib

    from .recordings import describe_recording

    notes: list[str] = []
    info = describe_recording(recording, _recording(fps, stereo, topic, world_frame, pose_topic), notes.append)
    if as_json:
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
            raise ParameterError(f"--k {text!r}: expected K values like 5, 1,3,5 or 1-10")
        out += list(range(int(a), int(b) + 1)) if dash else [int(a)]
    return sorted(set(out))


def _shard(text: str) -> tuple[int, int]:
    i, slash, n = text.partition("/")
    if not (slash and i.isdigit() and n.isdigit()):
        raise ParameterError(f"--shard {text!r}: expected i/n (e.g. 0/4)")
    return int(i), int(n)


def _existing_files(paths: list[Path]) -> None:
    from .errors import FileError

    for path in paths:
        if not path.is_file():
            raise FileError(path, "is a folder, not a JSONL file" if path.is_dir() else "file not found")


@eval_app.command("run")
@user_errors
@resumable()
def eval_run(
    frames_root: Path = typer.Option(..., help="Folder holding the episodes as OpenEQA lays them out "
                                               "(hm3d-v0/<episode>/NNNNN-rgb.png ...)."),
    answerer: str = typer.Option(..., "--answerer", "-a", help="hf:..., openai:... or blind:..."),
    out: Path = typer.Option(..., "--out", "-o", help="Predictions JSONL (appended to; re-running resumes)."),
    method: list[str] = typer.Option(["ours"], "--method", help="Preset or variant (ours:tau=0.9); repeatable."),
    ks: str = typer.Option("5", "-k", "--k", help="K values: 5, 1,3,5 or 1-10."),
    setting: list[str] = typer.Option(["original"], "--setting", help="original and/or no-rotation; repeatable."),
    source: str = typer.Option("hm3d", help="hm3d, scannet or all."),
    subset: Optional[str] = typer.Option(None, help="a-eqa: the 184-question subset."),
    questions: Optional[Path] = typer.Option(None, help="Another question file in OpenEQA's schema."),
    limit: Optional[int] = typer.Option(None, help="Only the first N questions (a trial run)."),
    shard: str = typer.Option("0/1", help="i/n: this machine's share of the episodes."),
    strict: bool = typer.Option(False, "--strict", help="Fail on a missing episode instead of skipping it."),
    base_url: Optional[str] = _base_url("openai: server URL."),
    interpolation: Optional[str] = _INTERPOLATION, keep: str = _KEEP,
    cache: Optional[Path] = _CACHE, device: Optional[str] = _DEVICE,
    engine: str = typer.Option("local", "--engine", help="local, or ray: episodes are spread over actors holding "
                                                         "the relevance models; answers stay here."),
    ray_address: Optional[str] = _RAY_ADDRESS, actors: int = _ACTORS, quiet: bool = _QUIET,
):
    """Run methods x K x settings over OpenEQA questions, appending predictions as they come."""
    from .answer import load_answerer
    from .answer.spec import check_answerer_spec
    from .checks import check_at_least, check_choice
    from .evaluation.openeqa import load_questions
    from .evaluation.runs import check_run, run_evaluation

    check_choice(source, ("hm3d", "scannet", "all"), "--source")
    check_at_least(limit, 1, "--limit")
    check_answerer_spec(answerer)
    _ray_options(engine, ray_address, actors)
    qs = load_questions(source, subset, questions)[:limit]
    k_values, share = _int_list(ks), _shard(shard)
    check_run(qs, method, k_values, setting, frames_root, out, share, cache,  # before any model loads
              None if engine == "ray" else device, keep, interpolation, answerer)
    runner = None
    if engine == "ray":
        from .engines.ray_engine import RayEngine, connect

        connect(ray_address)  # an unreachable cluster fails here, before any model loads
        runner = RayEngine(device=device, actors=actors, address=ray_address)
        runner.resolve_device()  # the actors' device, which the cluster must have
    vlm = load_answerer(answerer, base_url=base_url, device=device)
    summary = run_evaluation(qs, method, k_values, setting, frames_root, vlm, out, share, strict,
                             cache, device, show_progress=not quiet and sys.stderr.isatty(), keep=keep,
                             interpolation=interpolation, engine=runner,
                             report=lambda m: err.print(f"[yellow]{m}[/]", highlight=False))
    missing = sum(summary.missing_episodes.values())
    typer.echo(f"{summary.written} predictions written, {summary.skipped} already done, "
               f"{len(summary.missing_episodes)} episodes missing ({missing} questions): {out}")


@eval_app.command("judge")
@user_errors
@resumable()
def eval_judge(
    predictions: list[Path] = typer.Argument(..., help="Prediction JSONL files (shards are merged)."),
    judge: str = typer.Option(..., help="openai:<model>, e.g. openai:gpt-4-turbo-2024-04-09."),
    out: Path = typer.Option(..., "--out", "-o", help="Judged JSONL."),
    base_url: Optional[str] = _base_url("Judge server URL."),
    judge_cache: Optional[Path] = typer.Option(None, "--cache", help="Judgement cache JSONL [default: beside --out]."),
    retries: int = typer.Option(2, help="Asks again this often for an unusable reply."),
    openeqa_truncation: bool = typer.Option(True, "--openeqa-truncation/--no-openeqa-truncation", help="Cut each "
                                            "prediction after its last period before judging, as OpenEQA's "
                                            "evaluate-predictions.py does (--no-openeqa-truncation: judge "
                                            "predictions whole)."),
    strict_marks: bool = typer.Option(False, "--strict-marks", help="Ask again for a mark outside 1-5 (and record "
                                      "a failure if it stays so) instead of clipping it into 1-5 as OpenEQA does."),
    quiet: bool = _QUIET,
):
    """Mark every prediction with LLM-Match."""
    import json as json_lib

    from .checks import check_at_least, check_output_file
    from .evaluation.judge import LLMMatchJudge, judge_predictions
    from .evaluation.runs import read_predictions

    model_name = _openai_model(judge, "judge")
    check_at_least(retries, 0, "--retries")
    check_output_file(out, "the judged file (--out)")
    _existing_files(predictions)
    records = read_predictions(predictions)
    llm = LLMMatchJudge(model_name, base_url=base_url, cache=judge_cache or out.with_suffix(".cache.jsonl"),
                        retries=retries, openeqa_truncation=openeqa_truncation, strict_marks=strict_marks)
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
    k: int = typer.Option(5, "-k", "--k", help="K of Tables 4, S3 and S4."),
):
    """Tables 2, 3, 4, S3, S4 (Markdown and CSV) and LLM-Match against K."""
    from .checks import check_at_least, check_folder
    from .evaluation.runs import read_predictions
    from .evaluation.tables import write_report

    check_at_least(k, 1, "--k")
    check_folder(out, "the report folder (--out)")
    _existing_files(judged)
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
@resumable()
def train_filter(
    data: Path = _DATA, split: str = _SPLIT, images: Optional[Path] = _IMAGES,
    judge: str = typer.Option(..., help="openai:<model> that labels questions SPECIFIC or GENERIC."),
    base_url: Optional[str] = _base_url("Its server URL."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder: labels cache, GENERIC list, filtered pairs."),
    verified: Optional[Path] = typer.Option(None, help="The verified GENERIC list: write the training pairs."),
    batch_size: int = typer.Option(50, help="Questions per request."),
    quiet: bool = _QUIET,
):
    """Label VQAv2 questions with an LLM; with --verified, drop the GENERIC ones from the training pairs."""
    import json as json_lib

    from .answer.openai_api import OpenAIAnswerer
    from .checks import check_at_least, check_folder
    from .training.question_filter import apply_verified, classify, read_verified, write_generic
    from .training.vqav2 import load_pairs

    model_name = _openai_model(judge, "labeller")
    check_at_least(batch_size, 1, "--batch-size")
    check_folder(out, "the output folder (--out)")
    if verified:
        _existing_files([verified])
    pairs = load_pairs(data, split, images)
    out.mkdir(parents=True, exist_ok=True)
    if verified:
        kept = apply_verified(pairs, read_verified(verified))
        with (out / "train_pairs.jsonl").open("w") as f:
            for p in kept:
                f.write(json_lib.dumps({"image": str(p.image), "question": p.question}) + "\n")
        typer.echo(f"{len(pairs)} pairs in, {len(kept)} out: {out / 'train_pairs.jsonl'}")
        return
    llm = OpenAIAnswerer(model_name, base_url=base_url)
    labels = classify([p.question for p in pairs], llm,
                      out / "question_labels.jsonl", batch_size, show_progress=not quiet and sys.stderr.isatty())
    n_generic = write_generic(labels, out / "generic_questions.txt")
    typer.echo(f"{len(pairs)} pairs, {len(labels)} distinct questions: {n_generic} GENERIC, listed in "
               f"{out / 'generic_questions.txt'} for you to verify; then rerun with --verified FILE")


@train_app.command("run")
@user_errors
@resumable()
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
    from pydantic import ValidationError

    from .checks import check_at_least, check_device, check_folder
    from .training.trainer import Example, TrainConfig, Trainer
    from .training.vqav2 import load_pairs

    try:
        config = TrainConfig(base=base, epochs=epochs, lr=lr, batch_size=batch_size, grad_accum=grad_accum,
                             qformer_chunk=qformer_chunk, checkpoint_every=checkpoint_every, max_steps=max_steps,
                             val_fraction=val_fraction, seed=seed)
    except ValidationError as exc:
        error = exc.errors()[0]
        raise ParameterError(f"--{str(error['loc'][0]).replace('_', '-')} {error.get('input')!r}: "
                             f"{error['msg']}") from None
    check_at_least(max_steps, 1, "--max-steps")
    check_device(device)
    check_folder(out, "the output folder (--out)")
    if pairs:
        examples = _read_pairs(pairs)
    else:
        examples = [Example(p.image, p.question) for p in load_pairs(data, split, images)]
    adapter = Trainer(config, examples, out, device, show_progress=not quiet and sys.stderr.isatty()).fit()
    typer.echo(f"adapter: {adapter}  (use it as --model blip2:{base}+{adapter})")


def _read_pairs(path: Path) -> list:
    """The (image, question) pairs of a `train filter` output file."""
    import json as json_lib

    from .errors import FileError
    from .training.trainer import Example

    _existing_files([path])
    examples = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            record = json_lib.loads(line)
            examples.append(Example(Path(record["image"]), record["question"]))
        except (ValueError, KeyError, TypeError):
            raise FileError(path, f"line {number} is not a JSON object with image and question") from None
    return examples


render_app = typer.Typer(no_args_is_help=True, help="Render HM3D scenes at OpenEQA's poses (equirectangular "
                                                    "episodes), and check renders against OpenEQA's frames.")
app.add_typer(render_app, name="render")
_UP = typer.Option("z", "--up", help="z: the scene is stored z-up (HM3D), y: standard y-up glTF.")
_WIDTH = typer.Option(2048, "--width", help="Equirectangular frame width in px (height = width / 2).")
_PERSPECTIVE = typer.Option(None, "--perspective", help="WxH: render pinhole frames (e.g. 1920x1080, OpenEQA's) "
                                                        "instead of equirectangular ones; off by default.")
_HFOV = typer.Option(90.0, "--hfov", help="Horizontal field of view of --perspective frames, degrees.")
_GPU = typer.Option(False, "--gpu", help="Require a GPU's EGL instead of Mesa's llvmpipe.")
_OVERWRITE = typer.Option(False, "--overwrite", help="Render every frame again, also where --out holds frames "
                                                     "rendered with other settings (refused without it).")


def _frame_spec(width: int, perspective: Optional[str], hfov: float):
    from .render.rasterizer import FrameSpec, parse_size

    return FrameSpec(width=width, perspective=parse_size(perspective) if perspective else None, hfov=hfov)


@render_app.command("scene")
@user_errors
@resumable()
def render_scene_cmd(
    scene: Path = typer.Argument(..., help="Scene file (.glb from hm3d-val-glb-v0.2, or any glTF trimesh reads)."),
    poses: Path = typer.Option(..., "--poses", help="Folder of NNNNN.txt 4x4 camera-to-world poses or OpenEQA "
                                                    "NNNNN.pkl agent states."),
    out: Path = typer.Option(..., "--out", "-o", help="Episode folder to write NNNNN-rgb.png and NNNNN.txt into."),
    width: int = _WIDTH, up: str = _UP, perspective: Optional[str] = _PERSPECTIVE, hfov: float = _HFOV,
    gpu: bool = _GPU, overwrite: bool = _OVERWRITE, quiet: bool = _QUIET,
):
    """Render one frame per pose; finished frames are skipped, so a re-run resumes (with the settings recorded in
    --out's render.json), and a frame whose pose changed is rendered again."""
    from .render.openeqa import render_scene
    from .render.scene import check_up

    written, skipped = render_scene(scene, poses, out, _frame_spec(width, perspective, hfov), check_up(up), gpu,
                                    show_progress=not quiet and sys.stderr.isatty(), overwrite=overwrite,
                                    report=lambda m: err.print(f"[yellow]{m}[/]", highlight=False, soft_wrap=True))
    typer.echo(f"{written} frames rendered, {skipped} already there: {out}")


@render_app.command("openeqa")
@user_errors
@resumable()
def render_openeqa_cmd(
    states_root: Path = typer.Option(..., help="Folder holding OpenEQA's states or pose files "
                                     "(hm3d-v0/<episode>/NNNNN.pkl or NNNNN.txt)."),
    scenes_root: Path = typer.Option(..., help="Folder holding the hm3d-val-glb-v0.2 scenes (searched for "
                                               "<scene>.glb)."),
    out: Path = typer.Option(..., "--out", "-o", help="Frames root to write hm3d-v0/<episode>/ into."),
    episode: Optional[list[str]] = typer.Option(None, "--episode", help="hm3d-v0/<episode>; repeatable "
                                                "[default: all HM3D episodes of the question set]."),
    shard: str = typer.Option("0/1", help="i/n: this machine's share of the episodes."),
    width: int = _WIDTH, up: str = _UP, perspective: Optional[str] = _PERSPECTIVE, hfov: float = _HFOV,
    gpu: bool = _GPU, overwrite: bool = _OVERWRITE, quiet: bool = _QUIET,
):
    """Render every HM3D episode of OpenEQA's question set from its state files (resumable, shardable)."""
    from .render.openeqa import render_openeqa
    from .render.scene import check_up

    summary = render_openeqa(states_root, scenes_root, out, _frame_spec(width, perspective, hfov), episode or [],
                             _shard(shard), check_up(up), gpu, show_progress=not quiet and sys.stderr.isatty(),
                             report=lambda m: err.print(f"[yellow]{m}[/]", highlight=False, soft_wrap=True),
                             overwrite=overwrite)
    typer.echo(f"{summary.episodes} episodes: {summary.written} frames rendered, {summary.skipped} already there, "
               f"{sum(map(len, summary.missing_scenes.values())) + len(summary.missing_states)} episodes missing: "
               f"{out}")


@render_app.command("check")
@user_errors
def render_check_cmd(
    episode: Path = typer.Argument(..., help="An OpenEQA episode extracted with poses (NNNNN-rgb.png, NNNNN.txt)."),
    scenes_root: Path = typer.Option(..., help="Folder holding the hm3d-val-glb-v0.2 scenes."),
    frames: int = typer.Option(5, "--frames", help="How many evenly spaced frames to compare."),
    up: str = _UP, gpu: bool = _GPU,
    hfov: float = typer.Option(90.0, "--hfov", help="Horizontal field of view to render the episode's frames "
                                                    "with, degrees (OpenEQA's HM3D frames: 90)."),
):
    """Render OpenEQA's own frames at their poses and print PSNR and SSIM against them."""
    import numpy as np

    from .render.check import check_episode
    from .render.scene import check_up

    results = check_episode(episode, scenes_root, frames, check_up(up), hfov, gpu)
    for r in results:
        typer.echo(f"{r.number:05d}  PSNR {r.psnr:6.2f} dB  SSIM {r.ssim:.4f}")
    typer.echo(f"mean over {len(results)} frames: PSNR {np.mean([r.psnr for r in results]):.2f} dB, "
               f"SSIM {np.mean([r.ssim for r in results]):.4f}")


@app.command()
@user_errors
def serve(
    host: str = typer.Option("127.0.0.1", help="Address to bind; anything but loopback needs a token."),
    port: int = typer.Option(8080, help="TCP port."),
    model: str = typer.Option("lite", "--model", "-m", help="Relevance model spec kept loaded."),
    method: str = _METHOD,
    answerer: Optional[str] = typer.Option(None, "--answerer", "-a", help="hf:..., openai:... or blind:... for "
                                           "/ask [default: none: /ask refuses]."),
    base_url: Optional[str] = _base_url("openai: server URL."),
    face_size: Optional[int] = typer.Option(None, help="Cube face size in px [default: frame width / 4]."),
    cache: Optional[Path] = typer.Option(None, "--cache", help="Cache folder: memories and the streamed "
                                         "episodes [default: $OMNIEQA_CACHE or ~/.cache/omnieqa]."),
    data: Optional[list[Path]] = typer.Option(None, "--data", help="A folder whose episodes may be opened by path, "
                                              "besides the cache; repeatable."),
    token: Optional[str] = typer.Option(None, "--token", envvar="OMNIEQA_TOKEN", help="Bearer token every route "
                                        "but /healthz requires; required off loopback, with at least 16 "
                                        "characters there [default: none]."),
    max_upload_mb: float = typer.Option(32.0, help="Largest request body in MB."),
    batch_frames: int = typer.Option(8, min=1, help="Frames encoded per published memory snapshot."),
    device: Optional[str] = typer.Option(None, help="cpu, cuda, cuda:1 ... [default: cuda when "
                                                      "available]."),
):
    """Serve episodes over HTTP: stream frames in, ask questions any time (API docs at /docs, a page at /)."""
    from .service.auth import check_token

    check_token(token, host)  # before the banner and the imports of the serving stack
    from .store import default_cache_dir
    from .service import ServeConfig, serve as run_server

    config = ServeConfig(model=model, method=method, face_size=face_size, cache=cache or default_cache_dir(),
                         data=tuple(data or ()), answerer=answerer, base_url=base_url, device=device,
                         batch_frames=batch_frames)
    err.print(f"omnieqa serve: http://{host}:{port}/ (API docs at /docs), cache {config.cache}", highlight=False)
    run_server(config, host, port, token, int(max_upload_mb * (1 << 20)))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
