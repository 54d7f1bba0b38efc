"""The `omnieqa` app: its command group, one-line errors, and what several command groups share."""

from __future__ import annotations

import contextlib
import functools
import importlib
import os
import sys
from collections.abc import MutableMapping
from pathlib import Path

import typer
import typer.core
import typer.main
from rich.console import Console
from rich.markup import escape

from ..collector import paused_during_startup
from ..errors import OmniEQAError, ParameterError, resumes

# the exceptions typer raises for what it validates itself: click's, or (typer >= 0.24) those of its vendored copy
_click_errors = sys.modules[typer.BadParameter.__module__]
err = Console(stderr=True)


def print_error(message: str) -> None:
    """One line on stderr: "error: MESSAGE" (the message's own line breaks and markup-like brackets kept out)."""
    err.print(f"[bold red]error:[/] {escape(' '.join(message.split()))}", highlight=False, soft_wrap=True)


def warn(message: str) -> None:
    """A warning a command reports on stderr while it goes on."""
    err.print(f"[yellow]{escape(message)}[/]", highlight=False, soft_wrap=True)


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
        print_error(exc.format_message().rstrip(".") + hint)
        raise typer.Exit(code=2) from None
    except KeyboardInterrupt as exc:
        err.print("interrupted; rerun to resume" if resumes(exc) else "interrupted", highlight=False)
        raise typer.Exit(code=130) from None


# Each command (or command group) and the module of this package that registers it, in the order `--help` lists
# them. A command's module is imported when the command is looked up, so `select` imports neither the other
# commands' modules nor their configurations (tests check this table against what the modules register).
COMMAND_MODULES = {"ingest": "ingest", "project": "ingest", "inspect": "ingest", "select": "select",
                   "ask": "select", "serve": "serve", "models": "serve", "eval": "evaluate", "render": "render",
                   "train": "train"}


class _LazyCommands(MutableMapping):
    """The root group's commands by name: every name of COMMAND_MODULES is listed, and a command not built yet
    is built on first access, after importing its module (which registers it with `app`)."""

    def __init__(self, built: dict):
        self._built = dict(built)

    def __getitem__(self, name: str):
        if name not in self._built and name in COMMAND_MODULES:
            importlib.import_module(f"{__package__}.{COMMAND_MODULES[name]}")
            # typer builds click commands only from a whole app: rebuild it, keeping the commands built already
            fresh = typer.main.get_command(app).commands
            self._built.update({key: fresh._built[key] for key in fresh._built.keys() - self._built.keys()})
        return self._built[name]

    def __setitem__(self, name: str, command) -> None:
        self._built[name] = command

    def __delitem__(self, name: str) -> None:
        del self._built[name]

    def __iter__(self):
        yield from COMMAND_MODULES
        yield from (name for name in self._built if name not in COMMAND_MODULES)

    def __len__(self) -> int:
        return len(COMMAND_MODULES.keys() | self._built.keys())


class _App(typer.core.TyperGroup):
    """The app's command group, built by typer for every run: its commands load when looked up
    (`_LazyCommands`), it reports errors with `_one_line_errors` while parsing its own options and running a
    command (which parses the command's), and it starts without the cycle collector (`collector`)."""

    def __init__(self, *, commands=None, **kwargs):
        super().__init__(commands=_LazyCommands(commands or {}), **kwargs)

    def main(self, *args, **kwargs):
        with paused_during_startup():
            return super().main(*args, **kwargs)

    def make_context(self, *args, **kwargs):
        with _one_line_errors():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx):
        with _one_line_errors():
            return super().invoke(ctx)


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=_App,
                  help="Question-conditioned viewpoint selection from 360-degree episodes.")


@app.callback()
def _library_settings() -> None:
    # torch's OpenMP threads (libgomp) spin after each parallel region by default: where other processes want the
    # cores, the spinning threads take them from those that work (a warm `select` took 0.6 s more CPU time,
    # measured on a loaded 2-core machine: more than half of its time beyond `import torch`). Waiting passively
    # keeps the thread count and every result. libgomp reads the variable when torch loads, which no
    # command has done before this callback; a user's own setting wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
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
        from ..store import cache_scope

        try:
            with cache_scope(kwargs.get("cache")):
                return command(*args, **kwargs)
        except OmniEQAError as exc:
            print_error(str(exc))
            raise typer.Exit(code=2) from None

    return wrapper


def show_progress(quiet: bool) -> bool:
    """Whether a command draws progress bars: not with --quiet, and only on a terminal."""
    return not quiet and sys.stderr.isatty()


def check_engine(engine) -> None:
    """Check an EnginePart's --engine, --ray-address and --actors together."""
    from ..engines import EngineError, check_engine as check_name

    check_name(engine.engine)
    if engine.engine != "ray" and (engine.ray_address is not None or engine.actors != 1):
        raise EngineError("--ray-address and --actors apply only with --engine ray")
    if engine.actors < 1:
        raise EngineError(f"--actors must be at least 1, got {engine.actors}")


def parse_shard(text: str) -> tuple[int, int]:
    """(i, n) of a --shard "i/n"."""
    i, slash, n = text.partition("/")
    if not (slash and i.isdigit() and n.isdigit()):
        raise ParameterError(f"--shard {text!r}: expected i/n (e.g. 0/4)")
    return int(i), int(n)


def existing_files(paths: list[Path]) -> None:
    """FileError for the first of `paths` that is not a file (the JSONL inputs of eval and train)."""
    from ..errors import FileError

    for path in paths:
        if not path.is_file():
            raise FileError(path, "is a folder, not a JSONL file" if path.is_dir() else "file not found")


def openai_model(spec: str, role: str) -> str:
    """The model name of an `openai:<model>` spec; judges and labellers must be served over that protocol."""
    from ..models.spec import SpecError

    backend, _, name = spec.partition(":")
    if backend != "openai" or not name:
        raise SpecError(f"{role} spec {spec!r}: expected openai:<model>")
    return name


def chosen_methods(method, **overrides) -> list:
    """The MethodConfigs a command's MethodPart names, `overrides` (the command line's settings; None: the
    method's) applied: FILE's method with --config FILE, else every --method spec (`config.load_method`), "ours"
    without either."""
    from ..config import load_config_file, load_method

    if method.config is not None and method.method:
        raise ParameterError(f"--config {method.config} and --method {', '.join(method.method)}: give one "
                             "(--config FILE is a method of your own, instead of a preset)")
    bases = [load_config_file(method.config)] if method.config is not None else \
        [load_method(spec) for spec in method.method or ["ours"]]
    return [base.override(**overrides) for base in bases]
