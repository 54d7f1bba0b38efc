"""The local transformers answerer on tiny Qwen2-VL and Qwen2.5-VL models built offline."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from omnieqa.answer import Prompt, load_answerer

SIZES = [(56, 56), (84, 112), (112, 168)]  # multiples of 28 within the pixel bounds: no resizing


@pytest.fixture
def images():
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in SIZES]


def test_prompt_has_one_numbered_image_block_per_image_in_order(tiny_qwen, images):
    answerer = load_answerer(f"hf:local:{tiny_qwen}", device="cpu")
    parts = Prompt.named("gpt4v").parts("Where is the mug?", images)
    inputs = answerer.inputs(parts)
    tok = answerer.processor.tokenizer
    ids = inputs["input_ids"][0].tolist()
    start, end, pad = (tok.convert_tokens_to_ids(t) for t in ("<|vision_start|>", "<|vision_end|>", "<|image_pad|>"))
    blocks, i = [], 0
    while i < len(ids):
        if ids[i] == start:
            j = ids.index(end, i)
            assert set(ids[i + 1:j]) == {pad}, "a vision block holds image pads only"
            blocks.append(j - i - 1)
            i = j
        i += 1
    # 14 px patches merged 2x2: an H x W image gives (H / 28) * (W / 28) tokens
    assert blocks == [(h // 28) * (w // 28) for h, w in SIZES]
    assert ids.count(pad) == sum(blocks)
    text = tok.decode(ids)
    assert text.index("Picture 1:") < text.index("Picture 2:") < text.index("Picture 3:")
    assert text.index("You are an intelligent question answering agent") < text.index("Picture 1:")
    assert text.index("Picture 3:") < text.index("User Query: Where is the mug?")
    assert inputs["image_grid_thw"].tolist() == [[1, h // 14, w // 14] for h, w in SIZES]


def test_generation_is_deterministic_and_counts_tokens(tiny_qwen, images):
    answerer = load_answerer(f"hf:local:{tiny_qwen}", device="cpu")
    first = answerer.answer("Where is the mug?", images)
    second = answerer.answer("Where is the mug?", images)
    assert first.text == second.text
    assert first.completion_tokens is not None and 1 <= first.completion_tokens <= 128
    assert first.prompt_tokens == answerer.inputs(Prompt.named("gpt4v").parts("Where is the mug?",
                                                                               images))["input_ids"].shape[1]
    blind_answerer = load_answerer(f"blind:hf:local:{tiny_qwen}", device="cpu")
    blind = blind_answerer.answer("Where is the mug?", images)
    blind_inputs = answerer.inputs(blind_answerer.prompt.parts("Where is the mug?"))
    assert blind.prompt_tokens == blind_inputs["input_ids"].shape[1] and "pixel_values" not in blind_inputs
    pad = answerer.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert pad not in blind_inputs["input_ids"][0].tolist()


def test_pixel_bounds_resize(tiny_qwen, images):
    answerer = load_answerer(f"hf:local:{tiny_qwen}", device="cpu", max_pixels=28 * 28 * 4)
    grid = answerer.inputs(["describe", images[2]])["image_grid_thw"][0].tolist()
    assert grid[1] * grid[2] <= 16, "max_pixels caps the visual tokens"


def test_no_torchvision_imported(tiny_qwen, images):
    load_answerer(f"hf:local:{tiny_qwen}", device="cpu").answer("q?", images[:1])
    assert "torchvision" not in sys.modules
