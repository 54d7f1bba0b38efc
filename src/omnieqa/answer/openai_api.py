"""`openai:<model>`: any server speaking OpenAI's chat-completions protocol (OpenAI, vLLM, other hosted models).

Images travel as base64 PNG data URLs, one `image_url` part each, in selection order; temperature 0, seed 1234,
at most 128 tokens. 429 and 5xx answers, timeouts and dropped connections are retried with exponential backoff
(honouring Retry-After); any other 4xx fails at once with the server's own message (a 401 also says what to do
with $OPENAI_API_KEY). A refused connection or an unknown host is retried once only: no server is there, and
backing off for a minute would not bring one. `check` asks the server's GET /models within a few seconds, so a
command can find an unreachable server before its heavy work.

Serving Qwen2-VL with vLLM for it (one image per selected view, views not resized beyond max_pixels):

    vllm serve Qwen/Qwen2-VL-72B-Instruct --tensor-parallel-size 4 --limit-mm-per-prompt '{"image": 10}' \\
        --mm-processor-kwargs '{"max_pixels": 1048576}' --max-model-len 32768
    omnieqa ask EPISODE "QUESTION" --answerer openai:Qwen/Qwen2-VL-72B-Instruct --base-url http://HOST:8000/v1
"""

from __future__ import annotations

import base64
import errno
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
CONNECT_RETRIES = 1     # a refused connection or unknown host: once more (a server restarting), then fail
PROBE_TIMEOUT = 10.0    # s, for `check`'s GET /models
_NO_ROUTE = {errno.ECONNREFUSED, errno.EHOSTUNREACH, errno.ENETUNREACH, errno.EADDRNOTAVAIL}


class _Failed(Exception):
    """One attempt that got no usable reply. kind: "status" (an HTTP error answer, `status` set), "timeout",
    "connect" (refused, unknown host, no route: nothing answers there) or "dropped" (cut mid-reply, not JSON)."""

    def __init__(self, kind: str, text: str, status: int | None = None, retry_after: float | None = None):
        super().__init__(text)
        self.kind, self.text, self.status, self.retry_after = kind, text, status, retry_after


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
        url = self.base_url + path
        data = json.dumps(body).encode()
        last, unreachable = "", 0
        for attempt in range(self.max_retries + 1):
            try:
                return self._once(url, data, self.timeout)
            except _Failed as failure:
                if failure.kind == "status" and failure.status not in RETRY_STATUS:
                    raise AnswerError(self._refused(url, failure)) from None
                if failure.kind == "connect":
                    unreachable += 1
                if unreachable > CONNECT_RETRIES:
                    raise AnswerError(_unreachable(url, failure, attempt + 1)) from None
                last = failure.text
                if attempt < self.max_retries:
                    time.sleep(max(self.backoff * 2 ** attempt, failure.retry_after or 0.0))
        raise AnswerError(f"{url}: gave up after {self.max_retries + 1} attempts; last: {last}")

    def check(self) -> None:
        """That the server answers and takes the key: GET /models within PROBE_TIMEOUT s (a refused connection
        or unknown host tried CONNECT_RETRIES + 1 times). AnswerError naming the URL when nothing answers there,
        or $OPENAI_API_KEY on a 401; any other answer, an error status too (some servers serve no /models),
        shows a server is there."""
        url = self.base_url + "/models"
        for attempt in range(CONNECT_RETRIES + 1):
            try:
                self._once(url, None, PROBE_TIMEOUT)
                return
            except _Failed as failure:
                if failure.status == 401:
                    raise AnswerError(self._refused(url, failure)) from None
                if failure.kind in ("status", "dropped"):
                    return
                if failure.kind == "timeout" or attempt == CONNECT_RETRIES:
                    raise AnswerError(_unreachable(url, failure, attempt + 1)) from None

    def _once(self, url: str, data: bytes | None, timeout: float) -> dict:
        """One request (POST of JSON `data`, or GET when None): the decoded JSON reply, or _Failed."""
        headers = {"Content-Type": "application/json"} if data is not None else {}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        request = urllib.request.Request(url, data=data, headers=headers, method="GET" if data is None else "POST")
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as exc:
            retry_after = exc.headers.get("Retry-After") if exc.headers else None
            wait = float(retry_after) if retry_after and retry_after.replace(".", "", 1).isdigit() else None
            raise _Failed("status", f"HTTP {exc.code}: {_server_message(exc)}", exc.code, wait) from None
        except (TimeoutError, socket.timeout):
            raise _Failed("timeout", f"no answer within {timeout:g} s") from None
        except urllib.error.URLError as exc:
            reason = exc.reason
            if isinstance(reason, (TimeoutError, socket.timeout)):
                raise _Failed("timeout", f"no answer within {timeout:g} s") from None
            if isinstance(reason, socket.gaierror) or getattr(reason, "errno", None) in _NO_ROUTE:
                raise _Failed("connect", f"cannot connect ({getattr(reason, 'strerror', None) or reason})") from None
            raise _Failed("dropped", f"cannot connect ({reason})") from None
        except (ConnectionError, json.JSONDecodeError) as exc:
            raise _Failed("dropped", f"{type(exc).__name__}: {exc}") from None

    def _refused(self, url: str, failure: _Failed) -> str:
        """The one-line error of an HTTP error status that is not retried; a 401 says what to do with the key."""
        text = f"{url}: {failure.text}"
        if failure.status == 401:
            text += ("; the server wants an API key: set $OPENAI_API_KEY" if not self.api_key else
                     "; the server refused the API key ($OPENAI_API_KEY)")
        return text


def _unreachable(url: str, failure: _Failed, attempts: int) -> str:
    tries = "1 attempt" if attempts == 1 else f"{attempts} attempts"
    return f"{url}: {failure.text} ({tries}); is the server running there? (--base-url, $OPENAI_BASE_URL)"


def _server_message(exc: urllib.error.HTTPError) -> str:
    try:
        payload = json.loads(exc.read() or b"{}")
    except (ValueError, OSError):
        return exc.reason or ""
    error = payload.get("error") if isinstance(payload, dict) else None
    if isinstance(error, dict):
        return str(error.get("message") or error)
    return str(error or payload or exc.reason)
