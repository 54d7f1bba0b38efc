"""The `omnieqa` command line (Typer): one module per command group, their options made from the configurations
(`omnieqa.config`) by `options.py`. A command's module is imported when the command is looked up
(`app.COMMAND_MODULES`), and each command imports what it uses when it runs, so `omnieqa --help` imports neither
torch nor transformers, and `omnieqa select` none of the other commands' modules."""

from __future__ import annotations

from .app import app, user_errors

__all__ = ["app", "main", "user_errors"]


def main() -> None:
    app()
