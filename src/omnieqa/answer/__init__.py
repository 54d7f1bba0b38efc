"""Answerers behind one protocol: local transformers VLMs, OpenAI-compatible servers, and the blind baseline."""

from .base import Answer, Answerer, AnswerError, BlindAnswerer, Prompt
from .spec import load_answerer

__all__ = ["Answer", "AnswerError", "Answerer", "BlindAnswerer", "Prompt", "load_answerer"]
