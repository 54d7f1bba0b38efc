"""The render package's error: a scene, pose or state file that cannot be used (printed on one line by the CLI)."""

from __future__ import annotations

from pathlib import Path

from ..errors import OmniEQAError


class RenderError(OmniEQAError, ValueError):
    """A scene, pose, state file or system library problem; the message names the file and what is wrong."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
