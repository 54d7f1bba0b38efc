"""Commands' options made from the configurations of `omnieqa.config.parts`: a command names the parts it takes,
and each chosen field becomes one Typer option with the field's flag, help and default.

    @takes(run=pick(RunPart, "as_json"), recording=pick(RecordingPart))
    def inspect(path: Path = typer.Argument(...), *, run: RunPart, recording: RecordingPart): ...

Typer reads the command's signature, so `takes` gives the command a signature with one keyword parameter per chosen
field (its annotation the field's type, its default a `typer.Option`), and calls it with one instance per part.
"""

from __future__ import annotations

import functools
import inspect
from typing import NamedTuple

import typer
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from rich.markup import escape

from ..config.parts import KValues


class Pick(NamedTuple):
    """Fields of one configuration that a command takes as options."""

    config: type[BaseModel]
    fields: tuple[str, ...]


def pick(config: type[BaseModel], *fields: str) -> Pick:
    """`fields` of `config` (all of them when none are named)."""
    unknown = set(fields) - set(config.model_fields)
    if unknown:
        raise TypeError(f"{config.__name__} has no field {sorted(unknown)[0]!r}")
    return Pick(config, fields or tuple(config.model_fields))


def flag_of(name: str, info: FieldInfo) -> str:
    """The option's long flag (or on/off pair) of field `name`: "--face-size", "--refine/--no-refine"."""
    return (info.json_schema_extra or {}).get("cli", "--" + name.replace("_", "-"))


def _shown_default(info: FieldInfo) -> str | bool:
    """Typer's show_default for a field: its "show" text, else "on"/"off" for a flag, "none" for None, else the
    value itself (True). A required field shows none (Typer marks it required)."""
    extra = info.json_schema_extra or {}
    if "show" in extra:
        return extra["show"]
    if info.is_required():
        return False
    if isinstance(info.default, bool):
        return "on" if info.default else "off"
    return "none" if info.default is None else True


def _k_values(text: str) -> KValues:
    """-k's parser: Typer reports its BadParameter as an invalid value of the option."""
    try:
        return KValues.parse(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


def typer_option(name: str, info: FieldInfo):
    """The `typer.Option` of field `name`: its flags, help (the description, its brackets kept from Rich's markup),
    default, env variable and, for K values, their parser."""
    extra = info.json_schema_extra or {}
    flags = [*([extra["short"]] if "short" in extra else []), flag_of(name, info)]  # Typer's errors name the first
    default = ... if info.is_required() else info.default
    kinds = (info.annotation, *getattr(info.annotation, "__args__", ()))
    parser = _k_values if KValues in kinds else None
    return typer.Option(default, *flags, help=escape(info.description or ""), show_default=_shown_default(info),
                        envvar=extra.get("envvar"), parser=parser, metavar="K" if parser else None)


def _parameters(parts: dict[str, Pick]) -> list[inspect.Parameter]:
    """One keyword parameter per chosen field, in the order the parts and their fields are given."""
    params = []
    for chosen in parts.values():
        for name in chosen.fields:
            info = chosen.config.model_fields[name]
            params.append(inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=typer_option(name, info),
                                            annotation=info.annotation))
    return params


def takes(**parts: Pick):
    """Decorate a command taking keyword arguments named as `parts`, one instance of each part's configuration,
    so that Typer sees the parts' fields as options. Two parts may not share a field name."""
    def decorate(command):
        own = [p for name, p in inspect.signature(command, eval_str=True).parameters.items() if name not in parts]
        added = _parameters(parts)
        names = [p.name for p in added]
        if len(set(names)) != len(names) or {p.name for p in own} & set(names):
            raise TypeError(f"{command.__name__}: an option is taken twice: {names}")

        @functools.wraps(command)
        def wrapper(*args, **kwargs):
            built = {part: chosen.config.model_construct(**{f: kwargs.pop(f) for f in chosen.fields})
                     for part, chosen in parts.items()}
            return command(*args, **kwargs, **built)

        params = own + added
        wrapper.__signature__ = inspect.Signature(params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        return wrapper

    return decorate


def required(value, flag: str):
    """`value`, which a command requires although its option is optional elsewhere (as Typer says it)."""
    from ..errors import ParameterError

    if value is None:
        raise ParameterError(f"Missing option '{flag}'")
    return value


def one(values: list | tuple | None, flag: str, default=None):
    """The single value of an option that eval run repeats (--method, -k) in a command that takes one."""
    from ..errors import ParameterError

    if not values:
        return default
    if len(values) > 1:
        raise ParameterError(f"{flag} {','.join(map(str, values))}: this command takes one")
    return values[0]
