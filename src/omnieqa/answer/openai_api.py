"""`openai:<model>`: any server speaking OpenAI's chat-completions protocol (OpenAI, vLLM, other hosted models).

Images travel as base64 PNG data URLs, one `image_url` part each, in selection order; temperature 0, seed 1234,
at most 128 tokens. 429 and 5xx answers, timeouts and dropped connections are retried with exponential backoff
(honouring Retry-After); any other 4xx fails at once with the server's own message.

Serving Qwen2-VL with vLLM for it (one image per selected view, views not resized beyond max_pixels):

    vllm serve Qwen/Qwen2-VL-72B-Instruct --tensor-parallel-size 4 --limit-mm-per-prompt '{"image": 10}' \\
        --mm-processor-kwargs '{"max_pixels": 1048576}' --max-model-len 32768
    omnieqa ask EPISODE "QUESTION" --answerer openai:Qwen/Qwen2-VL-72B-Instruct --base-url http://HOST:8000/v1
"""

from __future__ import annotations

import base64
import json
import os
import socket
import time
import urllib.error
import urllib.request
from typing import Sequence

import cv2
import numpy as np

from .base import MAX_NEW_TOKENS, SEED, Answer, AnswerError, Part, Prompt, PromptedAnswerer

RETRY_STATUS = {429, 500, 502, 503, 504}


def image_data_url(image: np.ndarray) -> str:
    """A uint8 RGB image as a base64 PNG data URL (lossless)."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise AnswerError("could not encode an image as PNG")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def chat_content(parts: Sequence[Part]) -> list[dict]:
    return [{"type": "text", "text": p} if isinstance(p, str) else
            {"type": "image_url", "image_url": {"url": image_data_url(p)}} for p in parts]


class OpenAIAnswerer(PromptedAnswerer):
    """Chat completions over HTTP with the standard library."""

    def __init__(self, model: str, base_url: str | None = None, api_key: str | None = None,
                 prompt: Prompt | None = None, timeout: float = 120.0, max_retries: int = 5,
                 backoff: float = 1.0, temperature: float = 0.0, seed: int | None = SEED):
        super().__init__(prompt)
        self.model = model
        self.spec = f"openai:{model}"
        self.base_url = (base_url or os.environ.get("OPENAI_BASE_URL") or "https://api.openai.com/v1").rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("OPENAI_API_KEY", "")
        self.timeout, self.max_retries, self.backoff = timeout, max_retries, backoff
        self.temperature, self.seed = temperature, seed

    def complete(self, parts: Sequence[Part], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        return self.chat([{"role": "user", "content": chat_content(parts)}], max_new_tokens)

    def chat(self, messages: list[dict], max_new_tokens: int = MAX_NEW_TOKENS) -> Answer:
        """One chat completion of `messages` as given (OpenAI's message format)."""
        body = {"model": self.model, "messages": messages, "temperature": self.temperature,
                "max_tokens": max_new_tokens}
        if self.seed is not None:
            body["seed"] = self.seed
        start = time.perf_counter()
        reply = self.post("/chat/completions", body)
        try:
            text = reply["choices"][0]["message"]["content"] or ""
        except (KeyError, IndexError, TypeError):
            raise AnswerError(f"{self.base_url}: a chat completion without choices[0].message.content: "
                              f"{json.dumps(reply)[:300]}") from None
        usage = reply.get("usage") or {}
        return Answer(text.strip(), time.perf_counter() - start, usage.get("prompt_tokens"),
                      usage.get("completion_tokens"))

    def post(self, path: str, body: dict) -> dict:
        """POST JSON with retries; the decoded JSON reply."""
        data = json.dumps(body).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        url = self.base_url + path
        last = ""
        for attempt in range(self.max_retries + 1):
            wait = self.backoff * 2 ** attempt
            try:
                request = urllib.request.Request(url, data=data, headers=headers, method="POST")
                with urllib.request.urlopen(request, timeout=self.timeout) as response:
                    return json.loads(response.read())
            except urllib.error.HTTPError as exc:
                message = _server_message(exc)
                if exc.code not in RETRY_STATUS:
                    raise AnswerError(f"{url}: HTTP {exc.code}: {message}") from None
                last = f"HTTP {exc.code}: {message}"
                retry_after = exc.headers.get("Retry-After") if exc.headers else None
                if retry_after and retry_after.replace(".", "", 1).isdigit():
                    wait = max(wait, float(retry_after))
            except (TimeoutError, socket.timeout):
                last = f"no answer within {self.timeout:g} s"
            except urllib.error.URLError as exc:
                if isinstance(exc.reason, (TimeoutError, socket.timeout)):
                    last = f"no answer within {self.timeout:g} s"
                else:
                    last = f"cannot connect ({exc.reason})"
            except (ConnectionError, json.JSONDecodeError) as exc:
                last = f"{type(exc).__name__}: {exc}"
            if attempt < self.max_retries:
                time.sleep(wait)
        raise AnswerError(f"{url}: gave up after {self.max_retries + 1} attempts; last: {last}")


def _server_message(exc: urllib.error.HTTPError) -> str:
    try:
        payload = json.loads(exc.read() or b"{}")
    except (ValueError, OSError):
        return exc.reason or ""
    error = payload.get("error") if isinstance(payload, dict) else None
    if isinstance(error, dict):
        return str(error.get("message") or error)
    return str(error or payload or exc.reason)
