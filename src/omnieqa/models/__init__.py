"""Relevance models behind one protocol (`base.RelevanceModel`), created from spec strings (`spec`)."""

from .._exports import lazy_getattr
from .base import Features, RelevanceModel, Scores
from .spec import ModelSpec, SpecError, load_model, parse_spec

_WHERE = {"Blip2Relevance": ".blip2", "CaptionRelevance": ".caption", "ClipRelevance": ".clip",
          "LiteRelevance": ".lite", "ModelLoadError": ".hub", "SiglipRelevance": ".clip"}
__all__ = ["Features", "ModelSpec", "RelevanceModel", "Scores", "SpecError", "load_model", "parse_spec", *_WHERE]
__getattr__ = lazy_getattr(__name__, _WHERE)
