"""Checks of settings that are cheap to make before anything heavy starts (a model load, a projection, a run).

Each raises the project's own error (ParameterError or FileError) with a message that names the setting, the
value and what is allowed, so the CLI reports it on one line before any model is loaded.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

from .errors import FileError, ParameterError

if TYPE_CHECKING:
    import torch


def check_choice(value, allowed: Iterable, name: str):
    """`value` if it is one of `allowed`."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ParameterError(f"{name} {value!r}: expected one of {', '.join(map(str, allowed))}")
    return value


def check_at_least(value, minimum, name: str, unit: str = ""):
    """`value` if it is None or >= minimum."""
    if value is not None and value < minimum:
        raise ParameterError(f"{name} {value}{unit}: must be {minimum}{unit} or more")
    return value


def check_face_size(face_size: int | None, frame_width: int) -> int | None:
    """A cube face size in px (None: the default, a quarter of the frame width) that is positive and at most the
    frames' width: faces beyond it only interpolate, and their buffers grow with the square of the size
    (100000 px would need about 180 GB per frame)."""
    if face_size is None:
        return None
    if face_size < 1:
        raise ParameterError(f"face size {face_size}: must be a positive number of pixels")
    if face_size > frame_width:
        raise ParameterError(f"face size {face_size} px: larger than the frames' width ({frame_width} px); "
                             f"{max(1, frame_width // 4)} px (a quarter of it) samples them one to one")
    return face_size


def check_device(device: "str | torch.device | None") -> "torch.device":
    """The requested torch device, checked to exist in this build and machine; None: CUDA when available, else
    the CPU."""
    import torch  # here, so that the NumPy-only modules that use the other checks do not import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        raise ParameterError(f"device {device!r}: not a device; use cpu, cuda, cuda:N or mps") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ParameterError(f"device {device!r}: {why}; use cpu (or install a CUDA build of torch)")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ParameterError(f"device {device!r}: there are only {torch.cuda.device_count()} CUDA devices "
                                 f"(cuda:0 to cuda:{torch.cuda.device_count() - 1})")
    elif parsed.type == "mps":
        if not torch.backends.mps.is_available():
            raise ParameterError(f"device {device!r}: MPS is not available on this machine; use cpu")
    elif parsed.type != "cpu":
        raise ParameterError(f"device {device!r}: unsupported; use cpu, cuda, cuda:N or mps")
    return parsed


def check_folder(path: str | Path, what: str) -> Path:
    """A folder that can be written to (it exists as a folder, or can be created: its nearest existing ancestor is
    a writable folder)."""
    path = Path(path)
    for existing in (path, *path.parents):
        if not existing.exists():
            continue
        if not existing.is_dir():
            problem = f"is a file; {what} must be a folder" if existing == path else \
                f"is a file, so {what} {path} cannot be created in it"
            raise FileError(existing, problem)
        if not os.access(existing, os.W_OK | os.X_OK):
            raise FileError(existing, f"is not writable, so {what} cannot be written there")
        return path
    return path


def check_output_file(path: str | Path, what: str) -> Path:
    """A file that can be written (or appended to): not a folder, and its folder can be written."""
    path = Path(path)
    if path.is_dir():
        raise FileError(path, f"is a folder; {what} is a file")
    check_folder(path.parent, f"the folder of {what}")
    return path


def is_loopback(host: str) -> bool:
    """Whether `host` (a name or an address) is this machine's loopback interface only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
