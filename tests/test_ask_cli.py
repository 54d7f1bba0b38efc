"""`omnieqa ask`: selection, then the answer, as JSON with per-stage seconds and in the report."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from chat_server import ChatServer, closed_port, completion, count_requests
from omnieqa.cli import app

runner = CliRunner()


def test_ask_json_with_a_server(sample_episode_dir, tiny_blip2, tmp_path):
    with ChatServer([(200, completion("On the sofa in the living room.", 40, 8), 0)]) as server:
        result = runner.invoke(app, ["ask", str(sample_episode_dir), "Where is the red sofa?", "--model",
                                     f"blip2:local:{tiny_blip2}", "--face-size", "64", "-k", "3", "--answerer",
                                     "openai:test-vlm", "--base-url", server.url, "--cache", str(tmp_path / "c"),
                                     "--json", "-q", "--out", str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["answer"] == "On the sofa in the living room." and data["answerer"] == "openai:test-vlm"
    assert (data["prompt_tokens"], data["completion_tokens"]) == (40, 8)
    assert set(data["seconds"]) == {"ingest", "scoring", "selection", "materialization", "answer"}
    assert all(v >= 0 for v in data["seconds"].values())
    content = server.requests[0]["body"]["messages"][0]["content"]
    assert [c["type"] for c in content].count("image_url") == 3
    page = (tmp_path / "out" / "report.html").read_text()
    assert "On the sofa in the living room." in page
    assert json.loads((tmp_path / "out" / "selection.json").read_text())["answer"] == data["answer"]


def test_ask_with_a_local_model(sample_episode_dir, tiny_qwen, tmp_path):
    result = runner.invoke(app, ["ask", str(sample_episode_dir), "Is there a bathtub?", "--method", "multi-frame",
                                 "-k", "2", "--answerer", f"hf:local:{tiny_qwen}", "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    assert "answer" in result.output and f"hf:local:{tiny_qwen}" in result.output


def test_ask_errors(sample_episode_dir, tmp_path):
    result = runner.invoke(app, ["ask", str(sample_episode_dir), "q?", "--answerer", "gpt4"])
    assert result.exit_code == 2 and "answerer spec 'gpt4'" in result.output
    result = runner.invoke(app, ["ask", str(sample_episode_dir), "q?", "--answerer", "openai:x", "--prompt",
                                 str(tmp_path / "missing.txt")])
    assert result.exit_code == 2 and "missing.txt: cannot read the prompt template" in result.output
    (tmp_path / "p.txt").write_text("no placeholder here")
    result = runner.invoke(app, ["ask", str(sample_episode_dir), "q?", "--answerer", "openai:x", "--prompt",
                                 str(tmp_path / "p.txt")])
    assert result.exit_code == 2 and "needs a {question} placeholder" in result.output


@pytest.fixture
def no_heavy_work(monkeypatch):
    """Makes loading a relevance model (the first step of ingest) fail the test: what runs must not reach it."""
    def load_model(*args, **kwargs):
        raise AssertionError("the relevance model was loaded before the answerer's server was checked")

    monkeypatch.setattr("omnieqa.pipeline.load_model", load_model)


def test_ask_fails_fast_in_one_line_when_nothing_answers(sample_episode_dir, tmp_path, monkeypatch, no_heavy_work):
    attempts = count_requests(monkeypatch)
    with closed_port() as port:
        url = f"http://127.0.0.1:{port}/v1"
        result = runner.invoke(app, ["ask", str(sample_episode_dir), "Where is the sofa?", "--model", "lite",
                                     "--answerer", "openai:m", "--base-url", url, "--cache", str(tmp_path / "cache"),
                                     "-q"])
    assert result.exit_code == 2, result.output
    assert result.output == (f"error: {url}/models: cannot connect (Connection refused) (2 attempts); is the server "
                             "running there? (--base-url, $OPENAI_BASE_URL)\n")
    assert attempts == [f"{url}/models"] * 2
    assert not (tmp_path / "cache").exists(), "nothing was ingested"


def test_ask_names_openai_api_key_when_the_server_wants_one(sample_episode_dir, tmp_path, monkeypatch,
                                                           no_heavy_work):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    args = ["ask", str(sample_episode_dir), "Where is the sofa?", "--model", "lite", "--answerer", "blind:openai:m",
            "--cache", str(tmp_path / "cache"), "-q"]
    with ChatServer([(200, completion("never asked"), 0)], api_key="sk-right") as server:
        missing = runner.invoke(app, [*args, "--base-url", server.url])
        monkeypatch.setenv("OPENAI_API_KEY", "sk-wrong")
        wrong = runner.invoke(app, [*args, "--base-url", server.url])
    assert missing.exit_code == wrong.exit_code == 2
    assert missing.output == (f"error: {server.url}/models: HTTP 401: Unauthorized; the server wants an API key: "
                              "set $OPENAI_API_KEY\n")
    assert wrong.output.endswith("the server refused the API key ($OPENAI_API_KEY)\n")
    assert len(server.probes) == 2 and server.requests == [], "no question was sent"
    assert not (tmp_path / "cache").exists(), "nothing was ingested"
