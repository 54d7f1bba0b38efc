"""The tests wait for events (a line on a pipe, a file renamed into a folder, a call made), never for the clock: a
deadline that a loaded machine can pass turns a slow run red, so none may be read, passed or counted out in sleeps."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

HELPERS = sorted((REPO / "tests").glob("*.py")) + [REPO / "src" / "omnieqa" / "testing.py"]
CLOCKS = {("time", "time"), ("time", "monotonic")}  # time.perf_counter measures durations; it decides nothing
WAITS = {"wait", "join", "communicate", "run", "check_output", "readline", "get"}  # what a timeout= would bound


def clock_reads(path: Path) -> list[str]:
    """`file:line: what` for each read of the wall clock and each timeout passed to a wait in a test file."""
    found = []
    tree = ast.parse(path.read_text(), str(path))
    for loop in ast.walk(tree):  # a sleep in a counted loop is a deadline too (so many tries of so long)
        if isinstance(loop, ast.For):
            found += [f"{path.name}:{n.lineno}: time.sleep() in a for loop" for n in ast.walk(loop)
                      if isinstance(n, ast.Call) and ast.unparse(n.func) == "time.sleep"]
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) \
                and (func.value.id, func.attr) in CLOCKS:
            found.append(f"{path.name}:{node.lineno}: {func.value.id}.{func.attr}()")
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        if name in WAITS and any(k.arg == "timeout" for k in node.keywords):
            found.append(f"{path.name}:{node.lineno}: {name}(timeout=...)")
    return sorted(found, key=lambda hit: int(hit.split(":")[1]))


def test_no_test_waits_on_the_clock():
    assert [hit for path in HELPERS for hit in clock_reads(path)] == []


def test_the_check_finds_a_deadline_and_a_bounded_wait(tmp_path):
    poll = tmp_path / "poll.py"
    poll.write_text("import time\ndeadline = time.monotonic() + 120\nwhile time.time() < deadline:\n    pass\n"
                    "proc.wait(timeout=120)\nstarted = time.perf_counter()\nfor _ in range(600):\n"
                    "    time.sleep(0.05)\nwhile True:\n    time.sleep(0.05)\n")
    assert clock_reads(poll) == ["poll.py:2: time.monotonic()", "poll.py:3: time.time()",
                                 "poll.py:5: wait(timeout=...)", "poll.py:8: time.sleep() in a for loop"]


def test_torch_threads_wait_without_spinning_here_and_in_children():
    """conftest's OMP_WAIT_POLICY: a child of the tests (a CLI test's `omnieqa`, a Ray worker) gets it, and its
    libgomp, which torch loads, spins 0 times instead of 300000 after a parallel region (OMP_DISPLAY_ENV reports
    the settings it runs with)."""
    assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    child = subprocess.run([sys.executable, "-c", "import torch; torch.ones(64, 64) @ torch.ones(64, 64)"],
                           env={**os.environ, "OMP_DISPLAY_ENV": "VERBOSE"}, capture_output=True, text=True,
                           check=True)
    if "GOMP_SPINCOUNT" not in child.stderr:
        pytest.skip("this torch's OpenMP is not GNU libgomp (the pinned CPU build's), which reports GOMP_SPINCOUNT")
    assert "GOMP_SPINCOUNT = '0'" in child.stderr, child.stderr
