"""The R-EQA-style selector: captions once per view, kept in the memory, reused by every question."""

from __future__ import annotations

import numpy as np

from chat_server import ChatServer, completion
from omnieqa.config import load_preset
from omnieqa.episode import load_episode
from omnieqa.memory import ProjectionSettings, build_memory
from omnieqa.models import load_model
from omnieqa.answer.caption import CAPTION_PROMPT, captions_to_tensor, tensor_to_captions
from omnieqa.pipeline import Pipeline


def test_captions_computed_once_and_reused(sample_episode_dir, tmp_path, monkeypatch):
    captions = ["a plain white wall"] * 30
    captions[8] = "a bed with white pillows and a quilt"
    captions[21] = "a red sofa with cushions"
    with ChatServer([(200, completion(c), 0) for c in captions]) as server:
        monkeypatch.setenv("OPENAI_BASE_URL", server.url)
        episode = load_episode(sample_episode_dir)
        settings = ProjectionSettings(face_size=32)
        model = load_model("caption:openai:captioner")
        memory = build_memory(episode, model, tmp_path / "cache", settings, batch_frames=5, show_progress=False)
        assert len(server.requests) == 30
        first = server.requests[0]["body"]["messages"][0]["content"]
        assert [c["type"] for c in first] == ["image_url", "text"] and first[1]["text"] == CAPTION_PROMPT
        assert model.captions(memory.features()) == captions
        scores = memory.score(["Where is the bed?", "Where can I sit on a sofa?"]).score
        assert int(np.argmax(scores[0])) == 8 and int(np.argmax(scores[1])) == 21
        # a new process with the same cache: no captioning at all
        again = build_memory(episode, load_model("caption:openai:captioner"), tmp_path / "cache", settings,
                             show_progress=False)
        again.score(["Is there a television?"])
        assert len(server.requests) == 30
        pipeline = Pipeline(load_preset("reqa-style").override(model="caption:openai:captioner", face_size=32),
                            cache_dir=tmp_path / "cache", show_progress=False)
        result = pipeline.select(episode, "Where is the bed?", k=3)
        assert result.selection.indices[0] == 8 and len(server.requests) == 30


def test_caption_bytes_round_trip():
    texts = ["", "a caf\u00e9 with a piano", "x" * 300]
    assert tensor_to_captions(captions_to_tensor(texts)) == texts
