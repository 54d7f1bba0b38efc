"""Typed configurations, each declared once.

`method.py`: a method (candidates + relevance model + selector + refinement), its presets and the `--method`
specs every command parses with `load_method`; every threshold is checked there. `parts.py`: the settings of every
other configurable part (projection, relevance, answerer, run, engine, recordings, evaluation, training, render,
serve), whose fields are also the command line's options: `omnieqa.cli.options` builds each command's options
from them, so a setting shared by several commands is spelled, described and defaulted once.
"""

from __future__ import annotations

from ..presets import preset_names
from .method import (SETTINGS, MethodConfig, PresetError, RefineConfig, SelectorConfig, _first_error,
                     load_config_file, load_method, load_preset)

__all__ = ["SETTINGS", "MethodConfig", "PresetError", "RefineConfig", "SelectorConfig", "load_config_file",
           "load_method", "load_preset", "preset_names", "_first_error"]
