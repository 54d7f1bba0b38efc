"""Relevance models behind one protocol (`base.RelevanceModel`), created from spec strings (`spec`)."""

from .base import Features, RelevanceModel, Scores
from .spec import ModelSpec, SpecError, load_model, parse_spec

__all__ = ["Features", "ModelSpec", "RelevanceModel", "Scores", "SpecError", "load_model", "parse_spec"]
