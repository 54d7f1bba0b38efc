"""The command line's start-up: a command imports its own module of `omnieqa.cli` and no other command's (every
command imported all of them, with their configurations, before doing anything), nor the libraries and modules
that only other work needs (OpenCV, refinement, the report, transformers), and the table that says which module
registers which command is what the modules register."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import SAMPLE_EPISODE

# What a `select` that only opens a memory, embeds the question and selects has no use for: OpenCV decodes and
# projects frames, refinement and the report run only when asked for, transformers loads transformers models.
_NOT_FOR_SELECT = ["cv2", "omnieqa.refine", "omnieqa.report", "transformers"]

# Runs `omnieqa ARGS` in a fresh Python and prints, as the last line of stderr, a JSON object: "own", the modules
# of omnieqa.cli and omnieqa.config it imported; "others", those of _NOT_FOR_SELECT it imported; "omp", the
# OMP_WAIT_POLICY in the environment when torch was imported (libgomp reads it then), null without torch.
_REPORTING_MODULES = f"""
import json, os, sys


class _TorchWatch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and "omp" not in seen:
            seen["omp"] = os.environ.get("OMP_WAIT_POLICY")

seen = {{}}
sys.meta_path.insert(0, _TorchWatch())
from omnieqa.cli import main
sys.argv = ["omnieqa", *sys.argv[1:]]
try:
    main()
finally:
    print(json.dumps({{"own": sorted(m for m in sys.modules if m.startswith(("omnieqa.cli", "omnieqa.config"))),
                      "others": sorted(m for m in {_NOT_FOR_SELECT!r} if m in sys.modules),
                      "omp": seen.get("omp")}}), file=sys.stderr)
"""

# Runs `omnieqa ARGS` in a fresh Python, then prints the JSON list of the configuration parts whose validators
# were built.
_PARTS_BUILT = """
import json, sys
import omnieqa.config.parts as parts
from omnieqa.cli import main
sys.argv = ["omnieqa", *sys.argv[1:]]
try:
    main()
except SystemExit:
    pass
print(json.dumps(sorted(name for name, part in vars(parts).items() if name.endswith("Part") and name != "_Part"
                        and part.__pydantic_complete__)))
"""

# Imports every command module of omnieqa.cli in turn and prints {command: module} of what each one registered
# with the app, and every command registered, in the order typer lists them (commands, then groups, each in the
# order registered): importing the modules in this order (by name) is what the package did before.
_REGISTERED = """
import importlib, json, pkgutil
import typer.main
import omnieqa.cli as cli
from omnieqa.cli.app import app

def names():
    return [c.name or typer.main.get_command_name(c.callback.__name__) for c in app.registered_commands] + \\
        [g.name for g in app.registered_groups]

owners = {}
for module in pkgutil.iter_modules(cli.__path__):
    if module.name == "__main__":  # `python -m omnieqa.cli`: it runs the app
        continue
    before = names()
    importlib.import_module(f"omnieqa.cli.{module.name}")
    owners.update({name: module.name for name in names() if name not in before})
print(json.dumps({"owners": owners, "order": names()}))
"""


def _report_of(*args: str, env: dict | None = None) -> tuple[int, dict]:
    done = subprocess.run([sys.executable, "-c", _REPORTING_MODULES, *args], capture_output=True, text=True, env=env)
    return done.returncode, json.loads(done.stderr.splitlines()[-1])


def _modules_imported_by(*args: str) -> tuple[int, list[str]]:
    code, report = _report_of(*args)
    return code, report["own"]


def _parts_built(*args: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", _PARTS_BUILT, *args], capture_output=True, text=True)
    return json.loads(done.stdout.splitlines()[-1])


def test_select_imports_no_other_commands_module(tmp_path):
    """`select --help` and a `select` that runs (to its one-line error on a missing episode) import the modules
    of omnieqa.cli that select uses, none of another command's."""
    own = ["omnieqa.cli", "omnieqa.cli.app", "omnieqa.cli.options", "omnieqa.cli.select", "omnieqa.config",
           "omnieqa.config.method", "omnieqa.config.parts"]
    assert _modules_imported_by("select", "--help") == (0, own)
    assert _modules_imported_by("select", str(tmp_path / "missing"), "where is the bed?") == (2, own)


def test_a_warm_select_imports_neither_opencv_nor_what_only_other_work_needs(tmp_path, seed_lite):
    """A `select --model lite` on an existing memory imports none of _NOT_FOR_SELECT: an eager import of one of
    them at the top of a module the select path imports, or a call into one on the way, makes this fail."""
    from typer.testing import CliRunner

    from omnieqa.cli import app

    cache = seed_lite(tmp_path / "cache")
    episode = tmp_path / "episode"
    episode.mkdir()
    for photo in sorted(SAMPLE_EPISODE.glob("*.jpg"))[:2]:  # two frames: 60 views to ingest, not 150
        (episode / photo.name).write_bytes(photo.read_bytes())
    made = CliRunner().invoke(app, ["ingest", str(episode), "--model", "lite", "--cache", str(cache), "-q",
                                    "--out", str(tmp_path / "ingest")])
    assert made.exit_code == 0, made.output
    select = ["select", str(episode), "where is the bed?", "--model", "lite", "--cache", str(cache), "-q", "--json"]
    code, report = _report_of(*select)
    assert (code, report["others"]) == (0, [])


def test_commands_let_torch_threads_wait_passively_unless_the_user_says_otherwise(tmp_path):
    """The command line sets OMP_WAIT_POLICY=PASSIVE before torch is imported (libgomp's spinning threads took a
    loaded machine's cores from those that work), and keeps a user's own OMP_WAIT_POLICY."""
    env = {name: value for name, value in os.environ.items() if name != "OMP_WAIT_POLICY"}  # conftest sets it
    missing = ("select", str(tmp_path / "missing"), "where is the bed?")
    code, report = _report_of(*missing, env=env)
    assert (code, report["omp"]) == (2, "PASSIVE")
    assert _report_of(*missing, env={**env, "OMP_WAIT_POLICY": "ACTIVE"})[1]["omp"] == "ACTIVE"


def test_every_command_is_listed_by_the_module_that_registers_it():
    """COMMAND_MODULES names, for every command the modules register, the module that registers it, in the order
    typer lists them when all are imported (so `omnieqa --help` lists every command, in the same order)."""
    from omnieqa.cli.app import COMMAND_MODULES

    done = subprocess.run([sys.executable, "-c", _REGISTERED], capture_output=True, text=True, check=True)
    registered = json.loads(done.stdout)
    assert registered["owners"] == COMMAND_MODULES
    assert registered["order"] == list(COMMAND_MODULES)


def test_a_command_builds_only_the_configuration_parts_it_takes(tmp_path):
    """`select --help` builds no part's validator, and `select` running (here to its one-line error on a missing
    episode) only those of parts it takes (`takes` makes them without validating), no other command's (eval's, train's, render's, serve's...: pydantic's defer_build)."""
    assert _parts_built("select", "--help") == []
    built = _parts_built("select", str(tmp_path / "missing"), "where is the bed?")
    assert set(built) <= {"MethodPart", "ProjectionPart", "RecordingPart", "RelevancePart", "RunPart"}, built


def test_help_lists_every_command_with_its_one_line_help():
    """`omnieqa --help` looks every command up, so each is listed with the start of its help, though none of their
    modules is imported before."""
    import re

    import typer.main
    from typer.testing import CliRunner

    from omnieqa.cli import app
    from omnieqa.cli.app import COMMAND_MODULES

    text = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "250"}).output
    commands = typer.main.get_command(app).commands
    for name in COMMAND_MODULES:
        start = " ".join(commands[name].help.split())[:40]
        assert re.search(rf"│ {name} +{re.escape(start)}", text), (name, start, text)
