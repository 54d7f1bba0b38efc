"""`omnieqa ask`: selection, then the answer, as JSON with per-stage seconds and in the report."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from chat_server import ChatServer, completion
from omnieqa.cli import app

runner = CliRunner()


def test_ask_json_with_a_server(sample_episode_dir, tiny_blip2, tmp_path):
    with ChatServer([(200, completion("On the sofa in the living room.", 40, 8), 0)]) as server:
        result = runner.invoke(app, ["ask", str(sample_episode_dir), "Where is the red sofa?", "--model",
                                     f"blip2:{tiny_blip2}", "--face-size", "64", "-k", "3", "--answerer",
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
                                 "-k", "2", "--answerer", f"hf:{tiny_qwen}", "--device", "cpu", "-q"])
    assert result.exit_code == 0, result.output
    assert "answer" in result.output and f"hf:{tiny_qwen}" in result.output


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
