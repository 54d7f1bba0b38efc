"""Relevance-model spec strings, the same in the CLI, configs and the Python API, and checkpoint sources.

    blip2[:<source>][+local:<LoRA adapter folder>]   BLIP-2 ITM (default checkpoint Salesforce/blip2-itm-vit-g-coco)
    clip:<source>                                   CLIP cosine similarity
    siglip:<source>                                 SigLIP cosine similarity and sigmoid probability
    lite                                            EfficientNet-Lite0 + MiniLM, packaged weights, no network
    caption:<answerer spec>                         R-EQA-style: caption every view, MiniLM cosine to the question
                                                    (registered by `omnieqa.answer.spec`: it is made of an answerer)

A checkpoint source says what it is, so nothing is guessed: `local:<folder>` is a folder on this machine,
`hf:<hub id>` (or the bare hub id) a Hugging Face hub checkpoint. Each backend is an entry of `omnieqa.registry`
(kind "model") with its config class below; `load_model` builds through the registry.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from .. import registry
from ..registry import SpecError

DEFAULT_CHECKPOINT = "Salesforce/blip2-itm-vit-g-coco"  # blip2's, here so that parsing a spec needs no torch


def _hub_id_problem(text: str) -> str | None:
    """Why `text` is no valid hub id (huggingface_hub's own rule), or None when it is one."""
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(text)
    except HFValidationError as exc:
        return str(exc).split("\n")[0]
    return None


def _path_spelled(text: str) -> bool:
    """Whether `text` is written as a path: /, . or ~ at the start, or a backslash."""
    return text.startswith(("/", ".", "~")) or "\\" in text


def looks_like_path(source: str) -> bool:
    """True for what can only be meant as a folder: written as a path, or no valid hub id."""
    return _path_spelled(source) or _hub_id_problem(source) is not None


@dataclass(frozen=True)
class Source:
    """Where a checkpoint comes from: a local folder ("local") or a hub id ("hf"). `str()` is its spelling in a
    spec: `local:<folder>`, or the bare hub id."""

    where: Literal["local", "hf"]
    location: str

    def __str__(self) -> str:
        return f"local:{self.location}" if self.where == "local" else self.location

    @classmethod
    def parse(cls, text: str, what: str = "checkpoint") -> "Source":
        """`local:<folder>` (the folder must exist), `hf:<hub id>` or a bare hub id; SpecError saying what to write
        otherwise. A bare or hf: id that names an existing file or folder here is refused too: transformers would
        load the folder, not the hub's checkpoint. what: the source's role in messages."""
        text = text.strip()
        where, sep, rest = text.partition(":")
        if sep and where == "local":
            # kept as written (~ expanded): a caption model's cache key holds its answerer's folder so spelled
            folder = os.path.expanduser(rest.strip())
            if not folder:
                raise SpecError(f"{what} local: names no folder; write local:<folder>")
            if not Path(folder).is_dir():
                raise SpecError(f"{what} local:{folder}: no such folder")
            return cls("local", folder)
        hub_id = rest.strip() if sep and where == "hf" else text
        if not hub_id:
            raise SpecError(f"{what}: empty; write local:<folder> or hf:<hub id>")
        if Path(hub_id).expanduser().exists() or _path_spelled(hub_id):
            raise SpecError(f"{what} {hub_id!r} is a path, not a hub id: write local:{hub_id}")
        problem = _hub_id_problem(hub_id)
        if problem:
            raise SpecError(f"{what} {hub_id!r}: not a hub id ({problem}); a folder is written local:<folder>")
        return cls("hf", hub_id)

    @classmethod
    def loaded(cls, location: str) -> "Source":
        """The source that `from_pretrained(location)` loads: the folder when one exists there (transformers looks
        for it first), else the hub id. For spelling a model's spec from the location it was built with."""
        return cls("local" if Path(location).is_dir() else "hf", str(location))


@dataclass(frozen=True)
class CheckpointSpec:
    """`clip:<source>`, `siglip:<source>`: a dual encoder loaded from one checkpoint."""

    name: str
    source: Source

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "CheckpointSpec":
        if not rest:
            raise SpecError(f"model spec {name!r}: {name} needs a checkpoint: {name}:local:<folder> or "
                            f"{name}:<hub id>")
        return cls(name, Source.parse(rest, f"{name} checkpoint"))

    def __str__(self) -> str:
        return f"{self.name}:{self.source}"


@dataclass(frozen=True)
class Blip2Spec:
    """`blip2[:<source>][+local:<adapter folder>]`: the BLIP-2 ITM checkpoint and an optional LoRA adapter (a
    folder, as `omnieqa train` writes it)."""

    name: str = "blip2"
    source: Source = Source("hf", DEFAULT_CHECKPOINT)
    adapter: Source | None = None

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "Blip2Spec":
        # folders may hold '+', hub ids never do: the adapter is what follows the last "+local:"
        checkpoint, plus, adapter = rest.rpartition("+local:") if "+local:" in rest else (rest, "", "")
        if not plus and "+" in rest and not rest.startswith("local:"):
            raise SpecError(f"model spec {name}:{rest}: the LoRA adapter after '+' is a folder: write "
                            f"+local:{rest.rpartition('+')[2]}")
        source = Source.parse(checkpoint, "blip2 checkpoint") if checkpoint.strip() else cls.source
        return cls(name, source, Source.parse("local:" + adapter, "LoRA adapter") if plus else None)

    def __str__(self) -> str:
        return f"{self.name}:{self.source}" + (f"+{self.adapter}" if self.adapter else "")


@dataclass(frozen=True)
class LiteSpec:
    """`lite`: the packaged EfficientNet-Lite0 + MiniLM model; it takes no checkpoint."""

    name: str = "lite"

    @classmethod
    def from_spec(cls, name: str, rest: str) -> "LiteSpec":
        if rest:
            raise SpecError(f"model spec {name}:{rest}: {name} takes no checkpoint (its weights are packaged)")
        return cls(name)

    def __str__(self) -> str:
        return self.name


def parse_spec(spec: str):
    """The config of a relevance-model spec string (see the module docstring); SpecError saying what is wrong."""
    return registry.parse("model", spec)


def load_model(spec, device=None, **kwargs):
    """Build the relevance model a spec (a string or its parsed config) names, through the registry."""
    config = parse_spec(spec) if isinstance(spec, str) else spec
    return registry.get("model", config.name).build(config, device=device, **kwargs)


def _blip2(config: Blip2Spec, **kwargs):
    from .blip2 import Blip2Relevance

    return Blip2Relevance(config.source.location, config.adapter and config.adapter.location, **kwargs)


def _clip(config: CheckpointSpec, **kwargs):
    from .clip import ClipRelevance

    return ClipRelevance(config.source.location, **kwargs)


def _siglip(config: CheckpointSpec, **kwargs):
    from .clip import SiglipRelevance

    return SiglipRelevance(config.source.location, **kwargs)


def _lite(config: LiteSpec, **kwargs):
    from .lite import LiteRelevance

    return LiteRelevance(**kwargs)


_TRANSFORMERS = "transformers; "
registry.builtin("model", "blip2", Blip2Spec, _blip2,
                  _TRANSFORMERS + "a BLIP-2 ITM checkpoint (hub id or local:<folder>); peft for a +local: adapter",
                  "BLIP-2 image-text matching: the paper's relevance (fine-tuned with a LoRA adapter)")
registry.builtin("model", "clip", CheckpointSpec, _clip, _TRANSFORMERS + "a CLIP checkpoint",
                  "CLIP cosine similarity, calibrated to BLIP-2's probability where a map is fitted")
registry.builtin("model", "siglip", CheckpointSpec, _siglip, _TRANSFORMERS + "a SigLIP checkpoint",
                  "SigLIP cosine similarity and its sigmoid probability")
registry.builtin("model", "lite", LiteSpec, _lite, "onnxruntime (packaged weights, no network)",
                  "EfficientNet-Lite0 ImageNet labels + MiniLM text embeddings, for CPUs and edge machines")
