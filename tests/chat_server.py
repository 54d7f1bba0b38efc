"""A real HTTP server on 127.0.0.1 speaking the chat-completions protocol, answering from a script."""

from __future__ import annotations

import json
import socket
import threading
import time
import urllib.request
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def completion(text: str, prompt_tokens: int = 11, completion_tokens: int = 3) -> dict:
    return {"id": "cmpl-test", "object": "chat.completion", "model": "test",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": prompt_tokens, "completion_tokens": completion_tokens}}


class ChatServer:
    """`script`: a list of (status, body, delay seconds), served in order; the last one repeats. A body is a dict,
    or a function of the request's JSON body that returns one (a judge whose mark depends on the prompt).
    Every POST's path, headers and JSON body is recorded in `requests`; GET /v1/models lists one model, and its
    path and headers are recorded in `probes`. api_key: every request without `Authorization: Bearer <api_key>`
    gets vLLM's 401 (as `vllm serve --api-key` answers)."""

    def __init__(self, script, api_key: str | None = None):
        self.script = list(script)
        self.requests: list[dict] = []
        self.probes: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802
                server.probes.append({"path": self.path, "headers": dict(self.headers)})
                if not self._authorized():
                    return
                if self.path == "/v1/models":
                    self._send(200, {"object": "list", "data": [{"id": "test", "object": "model"}]})
                else:
                    self._send(404, {"error": {"message": f"no route {self.path}"}})

            def do_POST(self):  # noqa: N802 (http.server's name)
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "headers": dict(self.headers), "body": body})
                if not self._authorized():
                    return
                status, payload, delay = server.script[min(len(server.requests), len(server.script)) - 1]
                time.sleep(delay)
                self._send(status, payload(body) if callable(payload) else payload)

            def _authorized(self) -> bool:
                if api_key is None or self.headers.get("Authorization") == f"Bearer {api_key}":
                    return True
                self._send(401, {"error": "Unauthorized"})
                return False

            def _send(self, status: int, payload: dict) -> None:
                data = json.dumps(payload).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (a timeout test)

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> "ChatServer":
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


@contextmanager
def closed_port():
    """A port on 127.0.0.1 that refuses connections: bound (so nothing else takes it meanwhile) but not listening."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield s.getsockname()[1]


def count_requests(monkeypatch) -> list[str]:
    """The URL of every request urllib opens from now on, in order (attempts, whether or not they connect)."""
    urls, real = [], urllib.request.urlopen

    def counting(request, *args, **kwargs):
        urls.append(request.full_url if isinstance(request, urllib.request.Request) else request)
        return real(request, *args, **kwargs)

    monkeypatch.setattr(urllib.request, "urlopen", counting)
    return urls
