"""The `omnieqa` command line (Typer): one module per command group, their options made from the configurations
(`omnieqa.config`) by `options.py`. Each command imports what it uses when it runs, so `omnieqa --help` imports
neither torch nor transformers."""

from __future__ import annotations

from . import evaluate, ingest, render, select, serve, train  # noqa: F401  (they register their commands)
from .app import app, user_errors

__all__ = ["app", "main", "user_errors"]


def main() -> None:
    app()
