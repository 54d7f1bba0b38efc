"""`make bench-gpu` (benchmarks/gpu.py) on a machine without CUDA: the correctness part on CPU fallbacks, every row
"skipped: no CUDA", the JSON's shape; a CUDA path that differs from its CPU reference stops the script."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "gpu.py"
sys.path.insert(0, str(SCRIPT.parent))
import gpu  # noqa: E402

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="with CUDA the script measures for minutes")


def run_script(tmp_path: Path, **env) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "bench-gpu.json"
    # caps sized for a GPU machine; a loaded CPU runs the checks several times slower
    run = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--work", str(tmp_path / "work"),
                          "--cap-scale", "10"],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO / "src"), **env})
    return run, json.loads(out.read_text())


def test_cpu_path_checks_on_cpu_fallbacks_and_skips_every_row(tmp_path):
    run, report = run_script(tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "torch.cuda.is_available(): False" in run.stdout
    assert report["cuda_available"] is False and report["device_name"] is None
    assert report["nvidia_smi"] is None or isinstance(report["nvidia_smi"], str)
    assert [c["check"] for c in report["correctness"]] == [name for name, _, _ in gpu.CHECKS]
    for check in report["correctness"]:
        assert check["passed"] is True and check["device"] == "cpu", check
        assert f"{check['title']:44s} passed: {check['difference']}" in run.stdout
    labels = [(g.name, label) for g in gpu.GROUPS for label in g.labels]
    assert [(r["group"], r["row"]) for r in report["rows"]] == labels
    for r in report["rows"]:
        assert r["status"] == "skipped: no CUDA" and r["value"] is None, r
        assert re.search(rf"^{re.escape(r['row'])}\s+skipped: no CUDA\s*$", run.stdout, re.M), r["row"]
    assert isinstance(report["wall_s"], float) and report["budget_s"] == gpu.DEFAULT_BUDGET


def test_a_cuda_path_that_differs_stops_the_script_with_the_difference(tmp_path):
    run, report = run_script(tmp_path, **{gpu.FAULT_ENV: "projection"})
    assert run.returncode == 1
    check = report["correctness"][-1]
    assert check["check"] == "projection" and check["passed"] is False
    assert f"FAILED: {check['difference']}" in run.stdout
    worst = float(re.match(r"([\d.]+) grey levels at most", check["difference"]).group(1))
    assert worst >= gpu.FAULT_DELTA > gpu.PROJECTION_MAX  # the moved value is what the difference shows
    assert "stopping before any measurement" in run.stdout
    assert report["rows"] == []  # nothing measured


def test_a_group_past_its_cap_is_cut_with_its_children(tmp_path):
    """A child that outlives its cap is killed with its process group, and its rows say where it was cut."""
    status, seconds = gpu.run_child("check", 0.5, tmp_path, "cpu", False)
    assert status == "cut" and 0.5 <= seconds < 30
    assert not (tmp_path / "check.json").exists()
    group = gpu.GROUPS[0]
    rows = gpu.group_rows(group, tmp_path, "cut at 1 s", seconds)
    assert [r["status"] for r in rows] == ["cut at 1 s"] * len(group.labels)
    assert [gpu.format_value(r) for r in rows] == ["cut at 1 s"] * len(group.labels)


def test_the_caps_fit_the_budget():
    """Every cap together (the checks' and each group's) is within the default budget of 8 minutes."""
    assert gpu.CHECK_CAP + sum(g.cap for g in gpu.GROUPS) <= gpu.DEFAULT_BUDGET == 480
