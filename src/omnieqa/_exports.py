"""Lazy public names of a subpackage: the defining module is imported on first use, so importing a package (or
one light module of it) never pays for torch or transformers it does not need."""

from __future__ import annotations

import importlib


def lazy_getattr(package: str, where: dict[str, str]):
    """A module `__getattr__` resolving `name` from the submodule `where[name]` (relative, e.g. ".trainer")."""

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(where[name], package), name)

    return __getattr__
