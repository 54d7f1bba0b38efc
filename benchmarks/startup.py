"""The command line's start-up, measured in fresh processes on this machine.

    python benchmarks/startup.py [--repeats 7]

Prints the median wall-clock and CPU time (user + sys) of `omnieqa --help`, of a warm `omnieqa select
examples/sample_episode Q --model lite` (its memory, lite's ONNX export and label embeddings made beforehand in a
temporary cache, so it only opens them, embeds the question and selects) and of `python -c "import torch"`, and
the select's ratio to that import: the median of each repeat's own ratio, the two timed back to back, so a change
of the machine's load moves both sides together. Goals: `--help` under 1 s; the ratio at most 1.2. On a shared
machine the CPU-time ratio is the steadier one.

A command starts with Python's cycle collector off and freezes its objects before the interpreter exits
(`omnieqa.collector`), which `python -c "import torch"` does not: part of the select's time saved is the
collections that the import pays. The last rows time the import as the command line runs it too, and the select's
ratio to that: what omnieqa itself adds to torch's start-up.

Every command runs with Python's bytecode cache on, as an installed package has it (`PYTHONDONTWRITEBYTECODE` is
dropped from their environment): torch's modules are compiled when it is installed, and with the variable set each
`select` would compile omnieqa's own ~50 modules again (0.11 s of CPU time measured on a loaded 2-core machine),
which is no start-up a user pays twice. The first, untimed `select` writes them.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from lite_speed import REPO, median_pair, median_ratio  # noqa: E402

QUESTION = "Where is the sofa?"


def timed_process(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s) of a child process."""
    r0, t0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    r1, t1 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
    return t1 - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7, help="Runs of each command (medians are printed).")
    args = parser.parse_args(argv)
    cache = Path(tempfile.mkdtemp()) / "cache"
    env = {**os.environ, "OMNIEQA_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    omnieqa = str(Path(sys.executable).with_name("omnieqa"))
    select = [omnieqa, "select", str(REPO / "examples" / "sample_episode"), QUESTION, "--model", "lite",
              "--cache", str(cache), "-q"]
    subprocess.run(select, check=True, env=env, stdout=subprocess.DEVNULL)  # the memory, export and embeddings
    help_ = [omnieqa, "--help"]
    torch = [sys.executable, "-c", "import torch"]
    torch_paused = [sys.executable, "-c", "import atexit, gc; gc.disable(); atexit.register(gc.freeze); import torch"]
    for command in (help_, torch):  # the files they read, in the page cache before any timing
        timed_process(command, env)
    helps = [timed_process(help_, env) for _ in range(args.repeats)]
    triples = [(timed_process(torch, env), timed_process(select, env), timed_process(torch_paused, env))
               for _ in range(args.repeats)]
    rows = [("omnieqa --help", median_pair(helps)),
            ("python -c 'import torch'", median_pair([p[0] for p in triples])),
            ("omnieqa select --model lite (warm)", median_pair([p[1] for p in triples])),
            ("import torch, collector as omnieqa's", median_pair([p[2] for p in triples]))]
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; medians of {args.repeats} runs")
    print(f"{'':<36} {'wall s':>7} {'CPU s':>7}")
    for name, (wall, cpu) in rows:
        print(f"{name:<36} {wall:7.2f} {cpu:7.2f}" + ("   (goal: under 1 s)" if name == rows[0][0] else ""))
    wall, cpu = median_ratio([p[1] for p in triples], [p[0] for p in triples])
    print(f"{'ratio, select to import torch':<36} {wall:7.2f} {cpu:7.2f}   (goal <= 1.2)")
    wall, cpu = median_ratio([p[1] for p in triples], [p[2] for p in triples])
    print(f"{'ratio, select to the import as ours':<36} {wall:7.2f} {cpu:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
