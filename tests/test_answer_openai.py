"""The OpenAI-compatible answerer against a real HTTP server in the test process."""

from __future__ import annotations

import base64
import socket

import cv2
import numpy as np
import pytest

from chat_server import ChatServer, closed_port, completion, count_requests
from omnieqa.answer import AnswerError, Prompt, load_answerer


def _images(n=3):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (24 + 8 * i, 32, 3), dtype=np.uint8) for i in range(n)]


def _decode(url: str) -> np.ndarray:
    assert url.startswith("data:image/png;base64,")
    buf = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_request_carries_prompt_images_in_order_and_greedy_settings(monkeypatch):
    monkeypatch.setenv("OPENAI_API_KEY", "sk-test")
    images = _images()
    with ChatServer([(200, completion("The mug is on the table."), 0)]) as server:
        answerer = load_answerer("openai:qwen2-vl", base_url=server.url)
        answer = answerer.answer("Where is the mug?", images)
    assert answer.text == "The mug is on the table." and (answer.prompt_tokens, answer.completion_tokens) == (11, 3)
    (request,) = server.requests
    assert request["path"] == "/v1/chat/completions"
    assert request["headers"]["Authorization"] == "Bearer sk-test"
    body = request["body"]
    assert body["model"] == "qwen2-vl" and body["temperature"] == 0 and body["max_tokens"] == 128
    assert body["seed"] == 1234
    content = body["messages"][0]["content"]
    assert [c["type"] for c in content] == ["text", "image_url", "image_url", "image_url", "text"]
    prompt = Prompt.named("gpt4v").template
    assert content[0]["text"] == prompt[:prompt.index("User Query")].rstrip("\n")
    assert content[-1]["text"] == "User Query: Where is the mug?"
    for part, image in zip(content[1:-1], images):
        assert np.array_equal(_decode(part["image_url"]["url"]), image)


def test_429_then_200_is_retried():
    with ChatServer([(429, {"error": {"message": "slow down"}}, 0), (503, {}, 0),
                     (200, completion("ok"), 0)]) as server:
        answer = load_answerer("openai:m", base_url=server.url, backoff=0.01).answer("q?", _images(1))
    assert answer.text == "ok" and len(server.requests) == 3


def test_400_fails_with_the_servers_message():
    with ChatServer([(400, {"error": {"message": "too many images: limit is 2"}}, 0)]) as server:
        with pytest.raises(AnswerError, match="HTTP 400: too many images: limit is 2"):
            load_answerer("openai:m", base_url=server.url, backoff=0.01).answer("q?", _images())
    assert len(server.requests) == 1, "a 4xx other than 429 is not retried"


def test_hung_server_times_out_clearly():
    with ChatServer([(200, completion("late"), 2.0)]) as server:
        answerer = load_answerer("openai:m", base_url=server.url, timeout=0.2, max_retries=1, backoff=0.01)
        with pytest.raises(AnswerError, match=r"gave up after 2 attempts; last: no answer within 0.2 s"):
            answerer.answer("q?", _images(1))


def test_a_refused_connection_is_tried_twice_not_for_a_minute(monkeypatch):
    attempts = count_requests(monkeypatch)
    with closed_port() as port:
        answerer = load_answerer("openai:m", base_url=f"http://127.0.0.1:{port}/v1", max_retries=5, backoff=0.01)
        url = f"http://127.0.0.1:{port}/v1/chat/completions"
        with pytest.raises(AnswerError) as caught:
            answerer.answer("q?", _images(1))
        assert str(caught.value) == (f"{url}: cannot connect (Connection refused) (2 attempts); is the server "
                                     "running there? (--base-url, $OPENAI_BASE_URL)")
        assert attempts == [url, url]
        with pytest.raises(AnswerError, match=f"^http://127.0.0.1:{port}/v1/models: cannot connect"):
            answerer.check()
    assert len(attempts) == 4


def test_an_unknown_host_is_tried_twice(monkeypatch):
    def no_such_host(host, *args, **kwargs):  # what a resolver answers for a name it does not know
        raise socket.gaierror(socket.EAI_NONAME, "Name or service not known")

    monkeypatch.setattr(socket, "getaddrinfo", no_such_host)
    attempts = count_requests(monkeypatch)
    answerer = load_answerer("openai:m", base_url="http://vllm.invalid:8000/v1", max_retries=5, backoff=0.01)
    with pytest.raises(AnswerError, match=r"^http://vllm.invalid:8000/v1/chat/completions: cannot connect \(Name "
                                          r"or service not known\) \(2 attempts\)"):
        answerer.answer("q?", _images(1))
    with pytest.raises(AnswerError, match=r"^http://vllm.invalid:8000/v1/models: cannot connect"):
        answerer.check()
    assert len(attempts) == 4


def test_a_server_error_is_still_retried_every_time():
    with ChatServer([(503, {"error": "overloaded"}, 0)]) as server:
        with pytest.raises(AnswerError, match="gave up after 4 attempts; last: HTTP 503: overloaded"):
            load_answerer("openai:m", base_url=server.url, max_retries=3, backoff=0.01).answer("q?", _images(1))
    assert len(server.requests) == 4


def test_a_server_that_wants_a_key_names_openai_api_key(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with ChatServer([(200, completion("ok"), 0)], api_key="sk-right") as server:
        answerer = load_answerer("openai:m", base_url=server.url, backoff=0.01)
        with pytest.raises(AnswerError, match=r"v1/models: HTTP 401: Unauthorized; the server wants an API key: "
                                              r"set \$OPENAI_API_KEY"):
            answerer.check()
        with pytest.raises(AnswerError, match=r"chat/completions: HTTP 401: .*set \$OPENAI_API_KEY"):
            answerer.answer("q?", _images(1))
        assert len(server.requests) == 1, "a 401 is not retried"
        monkeypatch.setenv("OPENAI_API_KEY", "sk-wrong")
        with pytest.raises(AnswerError, match=r"the server refused the API key \(\$OPENAI_API_KEY\)"):
            load_answerer("openai:m", base_url=server.url).check()
        monkeypatch.setenv("OPENAI_API_KEY", "sk-right")
        load_answerer("openai:m", base_url=server.url).check()
    assert server.probes[-1]["path"] == "/v1/models"
    assert server.probes[-1]["headers"]["Authorization"] == "Bearer sk-right"


def test_check_takes_any_answer_as_a_server_there():
    with ChatServer([(200, completion("ok"), 0)]) as server:
        load_answerer("openai:m", base_url=server.url).check()
        load_answerer("openai:m", base_url=server.url + "/elsewhere").check()  # 404: no /models, but a server
    assert [p["path"] for p in server.probes] == ["/v1/models", "/v1/elsewhere/models"] and not server.requests


def test_blind_sends_no_images_and_the_blind_prompt():
    with ChatServer([(200, completion("a bed"), 0)]) as server:
        answer = load_answerer("blind:openai:m", base_url=server.url).answer("What is in the bedroom?", _images())
    assert answer.text == "a bed"
    content = server.requests[0]["body"]["messages"][0]["content"]
    assert [c["type"] for c in content] == ["text"]
    expected = Prompt.named("blind-llm").template.replace("{question}", "What is in the bedroom?")
    assert content[0]["text"] == expected and "provide an appropriate guess" in expected


def test_bad_answerer_specs():
    from omnieqa.models import SpecError

    for bad in ["gpt4", "openai:", "blind:", "vllm:x"]:
        with pytest.raises(SpecError):
            load_answerer(bad)
