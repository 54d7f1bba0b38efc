"""The answerer protocol and the prompt: one `Answerer` for local models and servers alike.

An answerer completes an ordered list of parts, text strings and uint8 (H, W, 3) RGB images; `answer(question,
images)` builds that list from a prompt template: OpenEQA's multi-frame prompt by default, the instructions, then
the images in selection order, then the line that holds `{question}` ("User Query: ..."). Decoding is greedy, at
most 128 new tokens, seed 1234 where the backend takes one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Protocol, Sequence, Union, runtime_checkable

import numpy as np

from ..errors import OmniEQAError

Part = Union[str, np.ndarray]
MAX_NEW_TOKENS = 128
SEED = 1234


class AnswerError(OmniEQAError):
    """An answerer that cannot answer: a server's refusal, a timeout, a model that cannot load."""


@dataclass(frozen=True)
class Answer:
    text: str
    seconds: float
    prompt_tokens: int | None = None
    completion_tokens: int | None = None


@dataclass(frozen=True)
class Prompt:
    """A template with one `{question}`; images go right before the line that holds it."""

    template: str

    @classmethod
    def named(cls, name: str) -> "Prompt":
        """A packaged prompt: "gpt4v" (OpenEQA's multi-frame VLM prompt) or "blind-llm"."""
        return cls(resources.files("omnieqa.answer").joinpath(f"prompts/{name}.txt").read_text())

    @classmethod
    def from_file(cls, path: str | Path) -> "Prompt":
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise AnswerError(f"{path}: cannot read the prompt template ({exc.strerror})") from None
        if "{question}" not in text:
            raise AnswerError(f"{path}: a prompt template needs a {{question}} placeholder")
        return cls(text)

    def parts(self, question: str, images: Sequence[np.ndarray] = ()) -> list[Part]:
        """[instructions, *images, question line]; without images the filled template as one text."""
        if not images:
            return [self.template.replace("{question}", question)]
        at = self.template.index("{question}")
        line_start = self.template.rfind("\n", 0, at) + 1
        head = self.template[:line_start].rstrip("\n")
        tail = self.template[line_start:].replace("{question}", question)
        return [p for p in (head, *images, tail) if not (isinstance(p, str) and not p)]


@runtime_checkable
class Answerer(Protocol):
    spec: str

    def complete(self, parts: Sequence[Part], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        """Generate from text and images in the given order."""

    def answer(self, question: str, images: Sequence[np.ndarray]) -> Answer:
        """Answer a question about images given in selection order."""


class PromptedAnswerer(ABC):
    """`answer` through a prompt template; backends define `complete`."""

    spec = ""

    def __init__(self, prompt: Prompt | None = None):
        self.prompt = prompt or Prompt.named("gpt4v")

    def answer(self, question: str, images: Sequence[np.ndarray]) -> Answer:
        return self.complete(self.prompt.parts(question, images))

    @abstractmethod
    def complete(self, parts: Sequence[Part], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        """Generate from text and images in the given order."""


def spec_for_keys(answerer: Answerer) -> str:
    """The answerer's spec as cache keys hold it (a caption model's memory key names its captioner): its
    `key_spec` where that differs from `spec`, as an hf: answerer's does (keys were made before folders were
    written local:<folder>, and keep that spelling so that memories captioned then open without captioning
    again), else its `spec`."""
    return getattr(answerer, "key_spec", answerer.spec)


class BlindAnswerer:
    """`blind:<spec>`: the same model without images, with OpenEQA's blind-LLM prompt."""

    def __init__(self, inner: Answerer, prompt: Prompt | None = None):
        self.inner = inner
        self.spec = f"blind:{inner.spec}"
        self.key_spec = f"blind:{spec_for_keys(inner)}"
        self.prompt = prompt or Prompt.named("blind-llm")

    def complete(self, parts: Sequence[Part], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        return self.inner.complete([p for p in parts if isinstance(p, str)], max_new_tokens)

    def answer(self, question: str, images: Sequence[np.ndarray] = ()) -> Answer:
        return self.inner.complete(self.prompt.parts(question))
