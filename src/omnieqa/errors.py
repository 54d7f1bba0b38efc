"""Errors a user can act on. The CLI prints their message on one line and exits with code 2; anything else is a
bug and keeps its traceback. Most are also ValueErrors (MissingPackageError an ImportError), so code that
catches those keeps working."""

from __future__ import annotations

import contextlib
import re
from pathlib import Path


def counted(n: int, noun: str) -> str:
    """"1 frame", "5 frames": a count and its noun, in the plural unless it is one."""
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


class OmniEQAError(Exception):
    """Base class of every error caused by input, configuration or data (not by a bug)."""


class FileError(OmniEQAError, ValueError):
    """A file or folder that cannot be used; the message names it and the problem."""

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # rebuilt from its fields where it is unpickled (a Ray task's error on the driver)
        return type(self), (self.path, self.problem)


def read_json_file(path: str | Path, what: str):
    """The parsed content of a JSON file; FileError naming the file when it cannot be read or is not JSON.
    what: the file's role in the message ("the layout file")."""
    import json

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise FileError(path, f"cannot read {what} ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise FileError(path, f"is not JSON ({exc})") from None


class ImageError(FileError):
    """An image file that cannot be used; the message names the file and the problem."""


class EpisodeError(FileError):
    """An episode folder or one of its files that cannot be used."""


class resumable(contextlib.ContextDecorator):
    """Marks work that a rerun resumes (it keeps what it finished): a KeyboardInterrupt raised inside is tagged,
    so that the CLI says "interrupted; rerun to resume" instead of "interrupted". Use as `with resumable():` or
    as a decorator."""

    def __enter__(self) -> "resumable":
        return self

    def __exit__(self, kind, exc, traceback) -> bool:
        if isinstance(exc, KeyboardInterrupt):
            exc.resumes = True
        return False  # the interrupt goes on


def resumes(interrupt: KeyboardInterrupt) -> bool:
    """Whether `interrupt` stopped work marked `resumable`."""
    return getattr(interrupt, "resumes", False)


class ParameterError(OmniEQAError, ValueError):
    """A setting (command-line option, config field or function argument) whose value cannot be used; the
    message names the setting, the value and what is allowed."""


# import names (or the names transformers' messages use) whose pip package is called otherwise
_PIP_NAMES = {"google": "protobuf", "pil": "pillow", "cv2": "opencv-python-headless", "yaml": "pyyaml",
              "sklearn": "scikit-learn"}
_LIBRARY_NAMED = re.compile(r"requires the (\w[\w.-]*) library")


class MissingPackageError(OmniEQAError, ImportError):
    """A package that a requested feature needs is not installed; the message says how to install it."""

    def __init__(self, package: str, needed_for: str):
        self.package, self.needed_for = package, needed_for
        super().__init__(f"{needed_for} needs the {package!r} package, which is not installed: "
                         f"pip install {package}")

    def __reduce__(self):
        return type(self), (self.package, self.needed_for)

    @classmethod
    def from_import_error(cls, exc: ImportError, needed_for: str) -> "MissingPackageError | None":
        """The error naming the package whose absence caused `exc` (a failed import, or transformers' "X requires
        the Y library"), or None when `exc` names no package (then it is a bug)."""
        seen: BaseException | None = exc
        while seen is not None:
            if isinstance(seen, ModuleNotFoundError) and seen.name:
                name = seen.name.split(".")[0]
                return cls(_PIP_NAMES.get(name.lower(), name), needed_for)
            named = _LIBRARY_NAMED.search(str(seen))
            if isinstance(seen, ImportError) and named:
                name = named.group(1).lower()
                return cls(_PIP_NAMES.get(name, name), needed_for)
            seen = seen.__cause__ or seen.__context__
        return None
