"""The named method presets, one JSON file each (`omnieqa.config.load_preset` reads them)."""

from __future__ import annotations

from importlib import resources


def preset_names() -> list[str]:
    """The presets' names, sorted (importing nothing else, so `--help` can list them cheaply)."""
    return sorted(p.name[:-5] for p in resources.files(__name__).iterdir() if p.name.endswith(".json"))
