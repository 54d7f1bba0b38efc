"""The package's layout: imports flow one way, and no module or function grows past what a reader holds at once.

Every module under src/omnieqa is parsed with `ast` (nothing is imported), so function-level imports count as much
as module-level ones: an import inside a function is still a dependency, only a later one.
"""

from __future__ import annotations

import ast
import itertools
import re
from collections import defaultdict
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parent.parent / "src"
PACKAGE = SRC / "omnieqa"
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 60
# The data flow's lower layers: what runs work (engines) never reaches up to what asks for it.
ENGINES_NEVER_IMPORT = ("evaluation", "service", "cli")


def module_name(path: Path) -> str:
    """`omnieqa.engines.local` for src/omnieqa/engines/local.py (a package is its `__init__`'s name)."""
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported(name: str, path: Path, known: set[str]) -> list[tuple[str, int]]:
    """Every omnieqa module that the module `name` (file `path`) imports anywhere in its body, with the line:
    relative imports resolved; `from X import Y` names X.Y where that is a module, else X."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        found += [(t, node.lineno) for t in targets if t == "omnieqa" or t.startswith("omnieqa.")]
    return found


def top(module: str) -> str:
    """The top-level part a module belongs to: `engines` for omnieqa.engines.local, `cli` for omnieqa.cli."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "omnieqa"


def import_edges() -> dict[tuple[str, str], list[str]]:
    """(from part, to part) -> the imports that make that edge, as "module:line -> module"."""
    found = modules()
    known = set(found)
    edges: dict[tuple[str, str], list[str]] = defaultdict(list)
    for name, path in found.items():
        for target, line in imported(name, path, known):
            a, b = top(name), top(target)
            step = f"{name}:{line} -> {target}"
            if a != b and "omnieqa" not in (a, b) and step not in edges[a, b]:  # the package root is no layer
                edges[a, b].append(step)
    return edges


def find_cycle(edges: dict[tuple[str, str], list[str]]) -> list[str] | None:
    """One cycle of the part graph as its parts in order (the first repeated at the end), or None."""
    graph: dict[str, list[str]] = defaultdict(list)
    for a, b in sorted(edges):
        graph[a].append(b)
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def describe_chain(cycle: list[str], edges: dict[tuple[str, str], list[str]]) -> str:
    steps = []
    for a, b in itertools.pairwise(cycle):
        steps.append(f"  {a} -> {b}: " + "; ".join(edges[a, b][:3]))
    return " -> ".join(cycle) + "\n" + "\n".join(steps)


def test_the_graph_sees_function_level_and_relative_imports(tmp_path):
    """The parser itself: a relative import inside a function is found and resolved to its module."""
    source = tmp_path / "omnieqa" / "engines" / "x.py"
    source.parent.mkdir(parents=True)
    source.write_text("def f():\n    from ..evaluation.runs import W\n    from . import work\n")
    known = {"omnieqa.evaluation.runs", "omnieqa.engines.work"}
    found = imported("omnieqa.engines.x", source, known)
    assert found == [("omnieqa.evaluation.runs", 2), ("omnieqa.engines.work", 3)]


def test_find_cycle_names_the_chain():
    edges = {("a", "b"): ["omnieqa.a:1 -> omnieqa.b"], ("b", "c"): ["omnieqa.b.x:4 -> omnieqa.c"],
             ("c", "a"): ["omnieqa.c:9 -> omnieqa.a"]}
    assert find_cycle(edges) == ["a", "b", "c", "a"]
    assert "omnieqa.b.x:4 -> omnieqa.c" in describe_chain(find_cycle(edges), edges)
    assert find_cycle({("a", "b"): ["x"]}) is None


def test_no_import_cycle_between_top_level_parts():
    """The top-level subpackages and modules (engines, evaluation, service, models, pipeline, memory, cli, ...)
    form no cycle, counting imports made inside functions."""
    edges = import_edges()
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle between parts of omnieqa: " + describe_chain(cycle, edges)


@pytest.mark.parametrize("upper", ENGINES_NEVER_IMPORT)
def test_engines_never_import_what_drives_them(upper):
    chain = import_edges().get(("engines", upper), [])
    assert not chain, f"the engines import {upper}: " + "; ".join(chain)


def test_no_module_over_the_limit():
    counts = {path.relative_to(SRC): len(path.read_text().splitlines()) for path in modules().values()}
    long = [f"{path}: {n} lines" for path, n in counts.items() if n > MAX_MODULE_LINES]
    assert not long, f"modules over {MAX_MODULE_LINES} lines: " + ", ".join(long)


def test_no_function_over_the_limit():
    long = []
    for path in modules().values():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(SRC)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines: " + ", ".join(long)


def test_the_docs_pages_module_docstrings_name_exist():
    """A module docstring that sends its reader to a docs/ page (its history, its rules in detail) names one that
    is there."""
    named = {(path.relative_to(SRC), page) for path in modules().values()
             for page in re.findall(r"docs/[\w./-]+\.md", ast.get_docstring(ast.parse(path.read_text())) or "")}
    missing = [f"{path}: {page}" for path, page in sorted(named) if not (SRC.parent / page).is_file()]
    assert named and not missing, f"docs pages named but missing: {missing}"


# Calls that put bytes in a file; outside the store they would write without its atomic rename, fsync and orphan
# sweeping. `open(path, "w")` is allowed only on a temporary path the store handed out (`replacing`).
WRITERS = {"write_text", "write_bytes", "savefig", "imwrite", "replace", "rename", "move", "save_file"}


def test_every_file_is_written_through_the_store():
    """Outside `store/`, no module writes a file with a call of its own (`Path.write_text`, `savefig`,
    `cv2.imwrite`, `os.replace`, ...): every byte the project keeps goes through the storage package."""
    found = []
    for path in modules().values():
        if path.relative_to(PACKAGE).parts[0] == "store":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in WRITERS:
                if node.func.attr == "replace" and not (isinstance(node.func.value, ast.Name)
                                                        and node.func.value.id == "os"):
                    continue  # str.replace, dataclasses.replace
                found.append(f"{path.relative_to(SRC)}:{node.lineno} .{node.func.attr}(")
    assert not found, "files written outside omnieqa/store: " + ", ".join(found)
