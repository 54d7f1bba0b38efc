"""Relevance-model spec strings, the same in the CLI, configs and the Python API.

    blip2:<hub id or folder>[+<LoRA adapter folder>]   BLIP-2 ITM (default checkpoint Salesforce/blip2-itm-vit-g-coco)
    clip:<hub id or folder>                           CLIP cosine similarity
    siglip:<hub id or folder>                         SigLIP cosine similarity and sigmoid probability
    lite                                              EfficientNet-Lite0 + MiniLM, packaged weights, no network
    caption:<answerer spec>                           R-EQA-style: caption every view, MiniLM cosine to the question
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import OmniEQAError

BACKENDS = ("blip2", "clip", "siglip", "lite", "caption")


class SpecError(OmniEQAError, ValueError):
    """A model spec that does not parse."""


@dataclass(frozen=True)
class ModelSpec:
    backend: str
    source: str | None = None
    adapter: str | None = None

    def __str__(self) -> str:
        if self.backend == "lite":
            return "lite"
        return f"{self.backend}:{self.source}" + (f"+{self.adapter}" if self.adapter else "")


def parse_spec(spec: str) -> ModelSpec:
    """Parse a spec string; raises SpecError saying what a valid one looks like."""
    text = spec.strip()
    backend, sep, rest = text.partition(":")
    help_text = ("expected blip2:<hub id or folder>[+<adapter folder>], clip:<id or folder>, "
                 "siglip:<id or folder>, lite or caption:<answerer spec>")
    if backend not in BACKENDS:
        raise SpecError(f"model spec {spec!r}: unknown backend {backend!r}; {help_text}")
    if backend == "lite":
        if rest:
            raise SpecError(f"model spec {spec!r}: lite takes no checkpoint; {help_text}")
        return ModelSpec("lite")
    if backend == "caption":
        if not rest.strip():
            raise SpecError(f"model spec {spec!r}: caption needs an answerer spec, e.g. caption:hf:<folder>")
        return ModelSpec("caption", rest.strip())
    if not sep or not rest.strip():
        if backend == "blip2":
            from .blip2 import DEFAULT_CHECKPOINT

            return ModelSpec("blip2", DEFAULT_CHECKPOINT)
        raise SpecError(f"model spec {spec!r}: {backend} needs a checkpoint; {help_text}")
    source, plus, adapter = rest.rpartition("+") if "+" in rest else (rest, "", "")
    if plus and backend != "blip2":
        raise SpecError(f"model spec {spec!r}: only blip2 takes a +<adapter folder>")
    if plus and (not source or not adapter):
        raise SpecError(f"model spec {spec!r}: empty checkpoint or adapter around '+'; {help_text}")
    return ModelSpec(backend, source, adapter or None)


def load_model(spec: str | ModelSpec, device=None, **kwargs):
    """Build the relevance model a spec names (see the module docstring)."""
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    if parsed.backend == "blip2":
        from .blip2 import Blip2Relevance

        return Blip2Relevance(parsed.source, parsed.adapter, device=device, **kwargs)
    if parsed.backend == "clip":
        from .clip import ClipRelevance

        return ClipRelevance(parsed.source, device=device, **kwargs)
    if parsed.backend == "siglip":
        from .clip import SiglipRelevance

        return SiglipRelevance(parsed.source, device=device, **kwargs)
    if parsed.backend == "caption":
        from .caption import CaptionRelevance

        return CaptionRelevance(parsed.source, device=device, **kwargs)
    from .lite import LiteRelevance

    return LiteRelevance(device=device, **kwargs)
