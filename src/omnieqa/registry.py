"""Registries of the parts a method is made of: relevance models, selectors, candidate layouts and answerers.

Each part is registered by kind and name with its config class (what a spec string parses into), a build
function (config -> the part) and what it needs to run, the way open_clip registers its model configs. A spec
string is `<name>[:<rest>]`: the name picks the entry, the entry's config class parses the rest
(`config_cls.from_spec(name, rest)`, and `str(config)` spells it back). A user adds a part of their own with
`register` and selects it by name like a built-in one; `listing()` is what `omnieqa models` prints.

The built-in parts register themselves where they are defined (`_BUILTIN`), imported on first use so that
looking up a layout never imports torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable

from .errors import OmniEQAError

KINDS = ("model", "selector", "layout", "answerer")
# where each kind's built-in entries are registered (imported on first lookup of the kind); the caption model is
# made of an answerer, so the answerers' module registers it
_BUILTIN = {"model": ("omnieqa.models.spec", "omnieqa.answer.spec"), "selector": ("omnieqa.selectors",),
            "layout": ("omnieqa.layouts",), "answerer": ("omnieqa.answer.spec",)}
_WHAT = {"model": "relevance model", "selector": "selector", "layout": "layout", "answerer": "answerer"}


class SpecError(OmniEQAError, ValueError):
    """A spec string (relevance model, answerer, layout) or a registered name that does not parse."""


@dataclass(frozen=True)
class Entry:
    """One registered part. `build(config, **options)` makes it; `needs` says what it takes to run (packages,
    weights, a server), `description` what it is."""

    kind: str
    name: str
    config_cls: type
    build: Callable[..., Any]
    needs: str
    description: str

    def parse(self, rest: str) -> Any:
        """The config of spec `<name>:<rest>` (rest "" when the spec is the bare name)."""
        return self.config_cls.from_spec(self.name, rest)


_ENTRIES: dict[str, dict[str, Entry]] = {kind: {} for kind in KINDS}


def register(kind: str, name: str, config_cls: type, build: Callable[..., Any], needs: str,
             description: str) -> Entry:
    """Register (or replace) the part `name` of `kind`. A name is what a spec starts with, so it holds no ':'."""
    entry = _entry(kind, name, config_cls, build, needs, description)
    _entries(kind)[name] = entry  # the built-ins first, so a user's entry of the same name replaces its built-in
    return entry


def builtin(kind: str, name: str, config_cls: type, build: Callable[..., Any], needs: str, description: str) -> None:
    """`register` for the package's own parts, as their modules are imported: in the order they are defined, and
    never over an entry a user registered first."""
    _ENTRIES[kind].setdefault(name, _entry(kind, name, config_cls, build, needs, description))


def _entry(kind: str, name: str, config_cls: type, build: Callable[..., Any], needs: str, description: str) -> Entry:
    if kind not in KINDS:
        raise SpecError(f"unknown kind {kind!r}; the kinds are {', '.join(KINDS)}")
    if not name or ":" in name or name != name.strip():
        raise SpecError(f"{_WHAT[kind]} name {name!r}: must be non-empty, without ':' or surrounding spaces")
    return Entry(kind, name, config_cls, build, needs, description)


_LOADED: set[str] = set()  # the kinds whose built-in modules are imported (or being imported)


def _entries(kind: str) -> dict[str, Entry]:
    if kind not in _ENTRIES:
        raise SpecError(f"unknown kind {kind!r}; the kinds are {', '.join(KINDS)}")
    if kind not in _LOADED:
        _LOADED.add(kind)  # before the imports: the built-in modules register through here
        for module in _BUILTIN[kind]:
            importlib.import_module(module)
    return _ENTRIES[kind]


def names(kind: str) -> tuple[str, ...]:
    """The registered names of `kind`, in registration order."""
    return tuple(_entries(kind))


def _unknown(kind: str, name: str) -> str:
    return f"unknown {_WHAT[kind]} {name!r}; the registered {_WHAT[kind]}s are {', '.join(_entries(kind))}"


def get(kind: str, name: str) -> Entry:
    """The entry `name` of `kind`; SpecError listing the registered names when there is none."""
    entries = _entries(kind)
    if name not in entries:
        raise SpecError(_unknown(kind, name))
    return entries[name]


def parse(kind: str, spec: str) -> Any:
    """The config a spec string `<name>[:<rest>]` of `kind` names; SpecError when it does not parse (an unknown
    name: one line naming the spec and listing the registered names)."""
    name, _, rest = str(spec).strip().partition(":")
    if name.strip() not in _entries(kind):
        raise SpecError(f"{_WHAT[kind]} spec {spec!r}: {_unknown(kind, name.strip())}")
    return get(kind, name.strip()).parse(rest.strip())


def listing() -> list[dict[str, str]]:
    """Every registered part, kind by kind: [{"kind", "name", "needs", "description"}, ...]."""
    return [{"kind": e.kind, "name": e.name, "needs": e.needs, "description": e.description}
            for kind in KINDS for e in _entries(kind).values()]
