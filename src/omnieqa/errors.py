"""Errors a user can act on. The CLI prints their message on one line and exits with code 2."""

from __future__ import annotations

from pathlib import Path


class OmniEQAError(Exception):
    """Base class of every error caused by input, configuration or data (not by a bug)."""


class ImageError(OmniEQAError, ValueError):
    """An image file that cannot be used; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class EpisodeError(OmniEQAError, ValueError):
    """An episode folder or one of its files that cannot be used."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
