"""Answerers behind one protocol: local transformers VLMs, OpenAI-compatible servers, and the blind baseline; and
the caption relevance model made of one (`caption`)."""

from .._exports import lazy_getattr
from .base import Answer, Answerer, AnswerError, BlindAnswerer, Prompt
from .spec import load_answerer

_WHERE = {"CaptionRelevance": ".caption", "HFAnswerer": ".hf", "OpenAIAnswerer": ".openai_api"}
__all__ = ["Answer", "AnswerError", "Answerer", "BlindAnswerer", "Prompt", "load_answerer", *_WHERE]
__getattr__ = lazy_getattr(__name__, _WHERE)
