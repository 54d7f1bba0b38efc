"""The cycle collector during a command (`omnieqa.collector`): off while the command starts (torch's import),
on with the start-up's objects frozen where work begins (a long loop, a checkpoint), and, in a process that goes
on after the command, back as it was with nothing left frozen."""

from __future__ import annotations

import gc
import json
import subprocess
import sys
import weakref

import pytest

from omnieqa.collector import paused_during_startup, work_begins

# Runs `omnieqa ARGS` in a fresh Python and prints, as the last line of stderr after the interpreter's exit
# handlers ran, a JSON object: "torch_gc", whether the collector was on when torch was imported; "frozen", the
# objects frozen when the exit handlers registered before the command had run (they run after the command's own).
_REPORT = """
import atexit, gc, json, sys

class _TorchWatch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" and "torch_gc" not in seen:
            seen["torch_gc"] = gc.isenabled()

seen = {}
sys.meta_path.insert(0, _TorchWatch())
atexit.register(lambda: print(json.dumps({**seen, "frozen": gc.get_freeze_count()}), file=sys.stderr))
if sys.argv[1:] == ["--library"]:
    import omnieqa.progress, torch
else:
    from omnieqa.cli import main
    sys.argv = ["omnieqa", *sys.argv[1:]]
    main()
"""


def _report(*args: str) -> tuple[int, dict]:
    done = subprocess.run([sys.executable, "-c", _REPORT, *args], capture_output=True, text=True)
    return done.returncode, json.loads(done.stderr.splitlines()[-1])


class _Cycle:
    def __init__(self):
        self.me = self


def test_a_command_imports_torch_without_the_collector_and_exits_with_its_objects_frozen(tmp_path):
    """`select` (here to its one-line error on a missing episode, after torch's import) imports torch with the
    collector off and freezes what is left before the interpreter's shutdown collections; importing the library
    changes neither."""
    code, report = _report("select", str(tmp_path / "missing"), "where is the bed?")
    assert code == 2 and report["torch_gc"] is False
    assert report["frozen"] > 10_000, report  # torch's objects, and ours
    assert _report("--library") == (0, {"torch_gc": True, "frozen": 0})


def test_objects_frozen_where_work_began_are_collectable_again_after_the_command():
    with paused_during_startup():
        assert not gc.isenabled()
        alive = _Cycle()
        ref = weakref.ref(alive)
        work_begins()
        assert gc.isenabled() and gc.get_freeze_count() > 0
        del alive
        gc.collect()
        assert ref() is not None  # frozen: no collection walks it
        made = _Cycle()  # a cycle that long work makes is collected as usual
        made_ref = weakref.ref(made)
        del made
        gc.collect()
        assert made_ref() is None
    assert gc.isenabled() and gc.get_freeze_count() == 0
    gc.collect()
    assert ref() is None


def test_a_collector_the_caller_turned_off_stays_off():
    gc.disable()
    try:
        with paused_during_startup():
            work_begins()
            assert not gc.isenabled() and gc.get_freeze_count() == 0
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_long_loops_and_checkpoint_loads_turn_the_collector_on(tmp_path):
    from omnieqa.models.hub import ModelLoadError, load_pretrained
    from omnieqa.progress import progress_bar

    with paused_during_startup():
        states = [gc.isenabled() for _ in progress_bar(range(3), enabled=False)]
        assert states == [True] * 3
    with paused_during_startup():
        from transformers import AutoTokenizer

        with pytest.raises(ModelLoadError, match="does not exist"):
            load_pretrained(AutoTokenizer, str(tmp_path / "no-checkpoint"))
        assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_a_server_runs_with_the_collector_on(monkeypatch):
    import uvicorn

    import omnieqa.service.app as service_app
    from omnieqa.service.core import ServeConfig

    states = []
    monkeypatch.setattr(service_app, "Service", lambda config, answerer: object())
    monkeypatch.setattr(service_app, "create_app", lambda service, token, max_upload_bytes: object())
    monkeypatch.setattr(uvicorn, "run", lambda app, **kwargs: states.append(gc.isenabled()))
    with paused_during_startup():
        service_app.serve(ServeConfig())
    assert states == [True]
