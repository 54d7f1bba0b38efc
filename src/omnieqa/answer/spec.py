"""Answerer spec strings: `hf:<hub id or folder>`, `openai:<model>`, `blind:<answerer spec>`."""

from __future__ import annotations

from ..models.spec import SpecError
from .base import Answerer, BlindAnswerer, Prompt


def check_answerer_spec(spec: str) -> tuple[str, str]:
    """(backend, rest) of an answerer spec, checked without loading anything; raises SpecError."""
    backend, sep, rest = spec.strip().partition(":")
    if backend == "blind":
        if not rest:
            raise SpecError(f"answerer spec {spec!r}: blind needs an answerer, e.g. blind:openai:gpt-4o")
        check_answerer_spec(rest)
        return backend, rest
    if not sep or not rest:
        raise SpecError(f"answerer spec {spec!r}: expected hf:<hub id or folder>, openai:<model> or "
                        "blind:<answerer spec>")
    if backend not in ("openai", "hf"):
        raise SpecError(f"answerer spec {spec!r}: unknown backend {backend!r}; expected hf:, openai: or blind:")
    return backend, rest


def check_reachable(spec: str, base_url: str | None = None) -> None:
    """Before any heavy work: that the server of an openai: answerer (also under blind:) answers and takes the key
    (`OpenAIAnswerer.check`, a few seconds at most); raises AnswerError. An hf: answerer has no server to ask."""
    backend, rest = check_answerer_spec(spec)
    if backend == "blind":
        check_reachable(rest, base_url)
    elif backend == "openai":
        from .openai_api import OpenAIAnswerer

        OpenAIAnswerer(rest, base_url=base_url).check()


def load_answerer(spec: str, prompt: Prompt | None = None, base_url: str | None = None, device: str | None = None,
                  **kwargs) -> Answerer:
    """Build the answerer a spec names. base_url: for openai:; device: for hf:."""
    backend, rest = check_answerer_spec(spec)
    if backend == "blind":
        return BlindAnswerer(load_answerer(rest, base_url=base_url, device=device, **kwargs), prompt)
    if backend == "openai":
        from .openai_api import OpenAIAnswerer

        return OpenAIAnswerer(rest, base_url=base_url, prompt=prompt, **kwargs)
    from .hf import HFAnswerer

    return HFAnswerer(rest, prompt=prompt, device=device, **kwargs)
