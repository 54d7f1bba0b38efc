"""Answerer spec strings: `hf:<source>` (a transformers VLM from `local:<folder>` or a hub id, `models.spec.Source`),
`openai:<model>` (a model an OpenAI-compatible server serves) and `blind:<answerer spec>` (the same answerer
without images). Each is an entry of `omnieqa.registry` (kind "answerer") with its config class below."""

from __future__ import annotations

from dataclasses import dataclass

from .. import registry
from ..models.spec import Source, SpecError
from .base import Answerer, BlindAnswerer, Prompt

_EXPECTED = "expected hf:local:<folder>, hf:<hub id>, openai:<model> or blind:<answerer spec>"


@dataclass(frozen=True)
class HFSpec:
    """`hf:<source>`: a local transformers VLM."""

    name: str
    source: Source

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "HFSpec":
        if not rest:
            raise SpecError(f"answerer spec {name!r}: {_EXPECTED}")
        return cls(name, Source.parse(rest, f"{name} answerer checkpoint"))

    def __str__(self) -> str:
        return f"{self.name}:{self.source}"


@dataclass(frozen=True)
class OpenAISpec:
    """`openai:<model>`: the model name as the server knows it (any text: vLLM names models by their path)."""

    name: str
    model: str

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "OpenAISpec":
        if not rest:
            raise SpecError(f"answerer spec {name!r}: {name} needs a model name, e.g. {name}:gpt-4o")
        return cls(name, rest)

    def __str__(self) -> str:
        return f"{self.name}:{self.model}"


@dataclass(frozen=True)
class BlindSpec:
    """`blind:<answerer spec>`: the inner answerer, asked without images (OpenEQA's blind-LLM prompt)."""

    name: str
    inner: HFSpec | OpenAISpec | "BlindSpec"

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "BlindSpec":
        if not rest:
            raise SpecError(f"answerer spec {name!r}: {name} needs an answerer, e.g. {name}:openai:gpt-4o")
        return cls(name, check_answerer_spec(rest))

    def __str__(self) -> str:
        return f"{self.name}:{self.inner}"


def check_answerer_spec(spec: str):
    """The config of an answerer spec, checked without loading anything; SpecError saying what is wrong."""
    return registry.parse("answerer", spec)


def check_reachable(spec: str, base_url: str | None = None) -> None:
    """Before any heavy work: that the server of an openai: answerer (also under blind:) answers and takes the key
    (`OpenAIAnswerer.check`, a few seconds at most); raises AnswerError. An hf: answerer has no server to ask."""
    config = check_answerer_spec(spec)
    while isinstance(config, BlindSpec):
        config = config.inner
    if isinstance(config, OpenAISpec):
        from .openai_api import OpenAIAnswerer

        OpenAIAnswerer(config.model, base_url=base_url).check()


def load_answerer(spec, prompt: Prompt | None = None, base_url: str | None = None, device: str | None = None,
                  **kwargs) -> Answerer:
    """Build the answerer a spec (a string or its parsed config) names, through the registry. base_url: for
    openai:; device: for hf:."""
    config = check_answerer_spec(spec) if isinstance(spec, str) else spec
    return registry.get("answerer", config.name).build(config, prompt=prompt, base_url=base_url, device=device,
                                                       **kwargs)


def _hf(config: HFSpec, prompt=None, base_url=None, device=None, **kwargs) -> Answerer:
    from .hf import HFAnswerer

    return HFAnswerer(config.source.location, prompt=prompt, device=device, **kwargs)


def _openai(config: OpenAISpec, prompt=None, base_url=None, device=None, **kwargs) -> Answerer:
    from .openai_api import OpenAIAnswerer

    return OpenAIAnswerer(config.model, base_url=base_url, prompt=prompt, **kwargs)


def _blind(config: BlindSpec, prompt=None, **kwargs) -> Answerer:
    return BlindAnswerer(load_answerer(config.inner, **kwargs), prompt)


registry.builtin("answerer", "hf", HFSpec, _hf, "transformers; a vision-language checkpoint (hub id or "
                  "local:<folder>), a GPU for real-size ones", "a local transformers VLM (Qwen2-VL, Qwen2.5-VL, ...)")
registry.builtin("answerer", "openai", OpenAISpec, _openai, "an OpenAI-compatible server (--base-url; vLLM or a "
                  "hosted API) and its key in OPENAI_API_KEY", "a model behind an OpenAI-compatible chat API")
registry.builtin("answerer", "blind", BlindSpec, _blind, "what its inner answerer needs",
                  "OpenEQA's blind-LLM baseline: the inner answerer asked without images")


@dataclass(frozen=True)
class CaptionSpec:
    """`caption:<answerer spec>`: a relevance model made of an answerer that captions every view (so it is
    registered here, beside the answerers, and the models never import the answerers)."""

    name: str
    answerer: HFSpec | OpenAISpec | BlindSpec

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "CaptionSpec":
        if not rest:
            raise SpecError(f"model spec {name!r}: {name} needs an answerer spec, e.g. {name}:hf:local:<folder>")
        return cls(name, check_answerer_spec(rest))

    def __str__(self) -> str:
        return f"{self.name}:{self.answerer}"


def _caption(config: CaptionSpec, **kwargs):
    from .caption import CaptionRelevance

    return CaptionRelevance(str(config.answerer), **kwargs)


registry.builtin("model", "caption", CaptionSpec, _caption,
                  "an answerer to caption every view (its needs); the packaged MiniLM",
                  "R-EQA-style: each view's caption embedded with MiniLM, cosine to the question")
