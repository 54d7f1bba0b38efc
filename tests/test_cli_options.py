"""The command line's options come from the configurations: an option that several commands take is the same option
in all of them, a user's own preset comes in with --config FILE, and `omnieqa models` lists the registries."""

from __future__ import annotations

import json
import sys
import types
from collections import defaultdict

import typer.core
import typer.main
from rich.markup import escape
from typer.testing import CliRunner

from omnieqa.cli import app
from omnieqa.config import load_config_file, load_preset, parts

runner = CliRunner()
QUESTION = "Where is the red sofa?"


def _commands(command, path=()):
    """(command path, command) of every command (not group) of the app."""
    if hasattr(command, "commands"):
        for name, sub in command.commands.items():
            yield from _commands(sub, (*path, name))
    else:
        yield " ".join(path), command


def _options() -> dict[str, list[tuple[str, object]]]:
    """Every command's options by long flag: {"--model": [("ingest", option), ("select", option), ...]}."""
    by_flag = defaultdict(list)
    for path, command in _commands(typer.main.get_command(app)):
        for param in command.params:
            if isinstance(param, typer.core.TyperOption) and param.name != "help":
                long = next(o for o in param.opts if o.startswith("--"))
                by_flag[long].append((path, param))
    return by_flag


def _described(option) -> tuple:
    """What must agree between the commands that share an option: its type, default, help, flags (short ones and
    an on/off pair's other half), env variable and shown default."""
    return (option.type_descriptor.annotation, option.default, option.help, sorted(option.opts),
            sorted(option.secondary_opts), option.envvar, option.show_default, option.multiple, option.required)


def test_a_shared_option_is_the_same_in_every_command():
    """An option of one name in several commands has one type, default, help and short flag in all (before the
    configurations, --answerer, --base-url, --cache, --candidates, --interpolation, --k ... differed)."""
    shared = {flag: uses for flag, uses in _options().items() if len(uses) > 1}
    for flag, uses in shared.items():
        first_path, first = uses[0]
        for path, option in uses[1:]:
            assert _described(option) == _described(first), (flag, first_path, path)
    # the settings the issue names are shared, not copied
    taking = {flag: {path for path, _ in uses} for flag, uses in shared.items()}
    assert {"select", "ask", "eval run", "eval report"} <= taking["--k"]
    assert {"ingest", "select", "ask", "serve"} <= taking["--model"]
    assert {"ask", "serve", "eval run", "eval judge", "train filter"} <= taking["--base-url"]
    assert {"select", "ask", "eval run", "serve"} <= taking["--method"] & taking["--config"]


def test_every_option_is_a_field_of_a_configuration():
    """No option is written by hand in a command: each one's help is a configuration field's description."""
    from omnieqa.config import MethodConfig

    configs = [c for c in vars(parts).values() if isinstance(c, type) and issubclass(c, parts._Part)]
    described = {escape(info.description) for c in configs for info in c.model_fields.values()}
    for flag, uses in _options().items():
        for path, option in uses:
            assert option.help in described, (path, flag)
    # an override's shown default is the method's own default, declared once in MethodConfig
    k = _options()["--k"][0][1]
    assert k.show_default == f"the method's, {MethodConfig.model_fields['k'].default}"


def _own_preset(tmp_path, tiny_blip2, **changes):
    """A user's preset file: the paper's method with the tiny BLIP-2, `changes` applied to its JSON."""
    data = {**load_preset("ours").model_dump(mode="json"), "name": "mine", "model": f"blip2:local:{tiny_blip2}",
            "fine_tuned": False}
    for key, value in changes.items():
        target, _, field = key.rpartition(".")
        (data[target] if target else data)[field] = value
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(data))
    return path


def _select(sample_episode_dir, tmp_path, *args):
    result = runner.invoke(app, ["select", str(sample_episode_dir), QUESTION, "--face-size", "64", "--cache",
                                 str(tmp_path / "cache"), "--json", "-q", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_config_file_is_a_preset_of_ones_own_and_flags_override_it(sample_episode_dir, tiny_blip2, tmp_path):
    own = _own_preset(tmp_path, tiny_blip2, k=3, **{"selector.gamma": 0.5, "selector.tau": 0.9})
    mine = _select(sample_episode_dir, tmp_path, "--config", str(own))
    variant = _select(sample_episode_dir, tmp_path, "--method", "ours:k=3,gamma=0.5,tau=0.9", "--model",
                      f"blip2:local:{tiny_blip2}")
    assert mine["method"] == "mine" and mine["k"] == 3 and len(mine["selected"]) == 3
    assert mine["selected"] == variant["selected"]  # the same method, reached through a preset's variant
    overridden = _select(sample_episode_dir, tmp_path, "--config", str(own), "-k", "2", "--tau", "0.5")
    assert overridden["k"] == 2 and overridden["config"]["method"]["selector"]["tau"] == 0.5
    assert overridden["config"]["method"]["selector"]["gamma"] == 0.5  # what the flags leave alone is the file's


def _one_line_error(result, *fragments):
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def test_a_bad_config_file_is_one_line_naming_the_file_and_field(sample_episode_dir, tiny_blip2, tmp_path):
    report = tmp_path / "report"
    select = ["select", str(sample_episode_dir), QUESTION, "--out", str(report), "--cache", str(tmp_path / "c")]
    for changes, field in [({"selector.gamma": 2.0}, "gamma 2"), ({"selector.gama": 0.1}, "selector.gama"),
                           ({"k": 0}, "k 0"), ({"candidates": "ring:0"}, "ring:0")]:
        path = _own_preset(tmp_path, tiny_blip2, **changes)
        _one_line_error(runner.invoke(app, [*select, "--config", str(path)]), f"config file {path}", field)
    path.write_text("{not json")
    _one_line_error(runner.invoke(app, [*select, "--config", str(path)]), str(path), "is not JSON")
    _one_line_error(runner.invoke(app, [*select, "--config", str(tmp_path / "nope.json")]), "nope.json")
    assert not report.exists() and not (tmp_path / "c").exists()  # nothing written
    good = _own_preset(tmp_path, tiny_blip2)
    _one_line_error(runner.invoke(app, [*select, "--config", str(good), "--method", "mmr"]),
                    "--config", "--method mmr: give one")
    bad = _own_preset(tmp_path, tiny_blip2, **{"selector.tau": 5})
    _one_line_error(runner.invoke(app, ["serve", "--config", str(bad), "--cache", str(tmp_path / "c")]),
                    f"config file {bad}", "tau 5")
    evaluation = ["eval", "run", "--frames-root", str(tmp_path), "--answerer", "blind:openai:m", "--out",
                  str(tmp_path / "p.jsonl"), "--config", str(bad)]
    _one_line_error(runner.invoke(app, evaluation), f"config file {bad}", "tau 5")
    assert not (tmp_path / "p.jsonl").exists() and not (tmp_path / "c").exists()


def test_serve_answers_with_its_own_preset_by_name(tiny_blip2, tmp_path):
    """serve --config FILE: the file's method is the default, asked for by its name; presets stay reachable."""
    from omnieqa.service import ServeConfig, Service

    own = load_config_file(_own_preset(tmp_path, tiny_blip2, k=2, **{"selector.tau": 0.5}))
    service = Service(ServeConfig(model=f"blip2:local:{tiny_blip2}", method=own.name, own_method=own,
                                  cache=tmp_path / "cache"))  # not started: no encoder thread to stop
    assert service.default == own.override(model=f"blip2:local:{tiny_blip2}")
    assert service.method_config("mine", k=4).k == 4
    assert service.method_config("ours").selector.tau == load_preset("ours").selector.tau


def test_commands_taking_one_value_refuse_several(sample_episode_dir, tmp_path):
    select = ["select", str(sample_episode_dir), QUESTION, "--cache", str(tmp_path / "c")]
    _one_line_error(runner.invoke(app, [*select, "-k", "1,3"]), "--k 1,3: this command takes one")
    _one_line_error(runner.invoke(app, [*select, "--method", "ours", "--method", "mmr"]),
                    "--method ours,mmr: this command takes one")
    _one_line_error(runner.invoke(app, ["ask", *select[1:]]), "Missing option '--answerer'")


def test_models_lists_the_registry_as_a_table_and_json(monkeypatch):
    rows = [{"kind": "relevance", "name": "lite", "needs": "nothing (offline)", "description": "EfficientNet-Lite0"},
            {"kind": "selector", "name": "dags", "needs": "a relevance model", "description": "Algorithm 1"}]
    registry = types.ModuleType("omnieqa.registry")
    registry.listing = lambda: rows
    monkeypatch.setitem(sys.modules, "omnieqa.registry", registry)
    monkeypatch.delattr("omnieqa.registry", raising=False)
    listed = runner.invoke(app, ["models", "--json"])
    assert listed.exit_code == 0 and json.loads(listed.stdout) == rows, listed.output
    table = runner.invoke(app, ["models"], env={"COLUMNS": "200"})
    assert table.exit_code == 0, table.output
    for row in rows:
        assert all(value in table.stdout for value in row.values()), table.stdout
