"""Relevance models behind one protocol (`base.RelevanceModel`), built from spec strings through the registry
(`spec`, `omnieqa.registry`). Only the spec names import eagerly: parsing a spec (`omnieqa models`, the CLI's
checks) needs no torch. The caption model, made of an answerer, lives in `omnieqa.answer.caption`."""

from .._exports import lazy_getattr
from .spec import Blip2Spec, CheckpointSpec, LiteSpec, Source, SpecError, load_model, parse_spec

_WHERE = {"Blip2Relevance": ".blip2", "ClipRelevance": ".clip", "Features": ".base", "LiteRelevance": ".lite",
          "ModelLoadError": ".hub", "RelevanceModel": ".base", "Scores": ".base", "SiglipRelevance": ".clip"}
__all__ = ["Blip2Spec", "CheckpointSpec", "LiteSpec", "Source", "SpecError", "load_model", "parse_spec", *_WHERE]
__getattr__ = lazy_getattr(__name__, _WHERE)
