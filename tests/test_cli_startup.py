"""The command line's start-up: a command imports its own module of `omnieqa.cli` and no other command's (every
command imported all of them, with their configurations, before doing anything), lets torch's threads wait
passively, and the table that says which module registers which command is what the modules register."""

from __future__ import annotations

import json
import os
import subprocess
import sys

# Runs `omnieqa ARGS` in a fresh Python and prints, as the last line of stderr, a JSON object: "own", the modules
# of omnieqa.cli and omnieqa.config it imported; "omp", the OMP_WAIT_POLICY in the environment when torch was
# imported (libgomp reads it then), null where it was not.
_REPORTING_MODULES = """
import json, os, sys


class _TorchWatch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and "omp" not in seen:
            seen["omp"] = os.environ.get("OMP_WAIT_POLICY")


seen = {}
sys.meta_path.insert(0, _TorchWatch())
from omnieqa.cli import main
sys.argv = ["omnieqa", *sys.argv[1:]]
try:
    main()
finally:
    print(json.dumps({"own": sorted(m for m in sys.modules if m.startswith(("omnieqa.cli", "omnieqa.config"))),
                      "omp": seen.get("omp")}), file=sys.stderr)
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


def _report_of(*args: str) -> tuple[int, dict]:
    """(exit code, report) of `omnieqa ARGS`, run without the OMP_WAIT_POLICY that conftest sets for the tests."""
    env = {name: value for name, value in os.environ.items() if name != "OMP_WAIT_POLICY"}
    done = subprocess.run([sys.executable, "-c", _REPORTING_MODULES, *args], capture_output=True, text=True, env=env)
    return done.returncode, json.loads(done.stderr.splitlines()[-1])


def _parts_built(*args: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", _PARTS_BUILT, *args], capture_output=True, text=True)
    return json.loads(done.stdout.splitlines()[-1])


def test_select_imports_no_other_commands_module(tmp_path):
    """`select --help` and a `select` that runs (to its one-line error on a missing episode) import the modules
    of omnieqa.cli that select uses, none of another command's."""
    own = ["omnieqa.cli", "omnieqa.cli.app", "omnieqa.cli.options", "omnieqa.cli.select", "omnieqa.config",
           "omnieqa.config.method", "omnieqa.config.parts"]
    assert _report_of("select", "--help") == (0, {"own": own, "omp": None})
    # torch is imported once the command runs, and by then the command line has asked libgomp's threads to wait
    # passively (spinning, they took a loaded machine's cores from the threads that work)
    assert _report_of("select", str(tmp_path / "missing"), "where is the bed?") == (2, {"own": own, "omp": "PASSIVE"})


def test_a_users_own_omp_wait_policy_is_kept(monkeypatch):
    from omnieqa.cli.app import _library_settings

    monkeypatch.setenv("HF_HUB_DISABLE_PROGRESS_BARS", "1")  # the callback's other switch, left as it is
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    _library_settings()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    monkeypatch.delenv("OMP_WAIT_POLICY")
    _library_settings()
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"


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
