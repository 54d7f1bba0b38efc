"""Answer latency of the local transformers answerer: five 512x512 views and OpenEQA's prompt.

    python benchmarks/answer_latency.py --arch real     # Qwen2-VL-2B architecture, random weights (GPU)
    python benchmarks/answer_latency.py --arch 7b       # Qwen2-VL-7B architecture, random weights (GPU)
    python benchmarks/answer_latency.py --arch tiny     # the test suite's tiny Qwen2-VL (CPU)

Prints the visual tokens per view and in all, prefill time (generating one token) and decode time per token
(up to 128 greedy tokens; the count actually decoded is printed, since random weights may stop early), median of
3 runs.
The model is saved and loaded back through `hf:local:<folder>`, the code path a real checkpoint takes.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


# Text and vision towers of the Qwen2-VL-Instruct checkpoints (their config.json), written here: no hub is reachable.
ARCHITECTURES = {
    "2b": dict(text=dict(vocab_size=151936, hidden_size=1536, intermediate_size=8960, num_hidden_layers=28,
                         num_attention_heads=12, num_key_value_heads=2),
               vision_hidden=1536, tie_word_embeddings=True),
    "7b": dict(text=dict(vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_hidden_layers=28,
                         num_attention_heads=28, num_key_value_heads=4),
               vision_hidden=3584, tie_word_embeddings=False),
}


def qwen2_vl_folder(folder: Path, size: str = "2b", device: str = "cpu") -> Path:
    """The Qwen2-VL-<size>-Instruct architecture (config written here) with random bf16 weights, initialised on
    `device` (a GPU builds the 7B in seconds, a CPU in minutes), and the tiny tokenizer (the special-token ids are
    mapped onto it; text ids stay within the model's vocabulary), saved."""
    import transformers

    from omnieqa.testing import QWEN_SPECIALS, make_qwen_tokenizer

    arch = ARCHITECTURES[size]
    tokenizer = make_qwen_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIALS}
    config = transformers.Qwen2VLConfig(
        text_config=dict(**arch["text"], max_position_embeddings=32768,
                         rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]},
                         bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"],
                         pad_token_id=ids["<|endoftext|>"]),
        vision_config=dict(depth=32, embed_dim=1280, hidden_size=arch["vision_hidden"], num_heads=16, mlp_ratio=4,
                           in_channels=3, patch_size=14, spatial_merge_size=2, temporal_patch_size=2),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=arch["tie_word_embeddings"])
    torch.manual_seed(0)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)  # built in bf16 directly: a 7B in fp32 first would take 32 GB
    try:
        with torch.device(device):
            model = transformers.Qwen2VLForConditionalGeneration(config)
    finally:
        torch.set_default_dtype(previous)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(folder)
    del model
    tokenizer.save_pretrained(folder)
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    Qwen2VLImageProcessorPil(size={"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 1280}, patch_size=14,
                             temporal_patch_size=2, merge_size=2).save_pretrained(folder)
    return folder


def measure(answerer, n_views: int = 5, size: int = 512, tokens: int = 128, runs: int = 3) -> dict:
    """Median seconds of prefill (one token) and of a `tokens`-token greedy answer from `n_views` random views of
    `size` px with OpenEQA's prompt; with the visual and total prompt tokens and the tokens actually decoded."""
    from omnieqa.answer import Prompt

    device = answerer.model.device
    rng = np.random.default_rng(0)
    views = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n_views)]
    parts = Prompt.named("gpt4v").parts("Where did I leave the blue mug?", views)
    inputs = answerer.inputs(parts)
    pad = answerer.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def timed(n: int) -> tuple[float, int]:
        sync()
        start = time.perf_counter()
        answer = answerer.complete(parts, max_new_tokens=n)
        sync()
        return time.perf_counter() - start, answer.completion_tokens

    timed(2)
    prefill = statistics.median(timed(1)[0] for _ in range(runs))
    answers = [timed(tokens) for _ in range(runs)]
    return {"visual_tokens": int((inputs["input_ids"] == pad).sum()),
            "prompt_tokens": int(inputs["input_ids"].shape[1]),
            "prefill_s": prefill, "answer_s": statistics.median(t for t, _ in answers), "decoded": answers[0][1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", choices=["real", "7b", "tiny"], default="real", help="real: the 2B architecture")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--size", type=int, default=512)
    args = parser.parse_args()
    from transformers.utils import logging as hf_logging

    from omnieqa.answer import load_answerer
    from omnieqa.testing import make_tiny_qwen_vl

    hf_logging.disable_progress_bar()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_tiny_qwen_vl(Path(tmp) / "q") if args.arch == "tiny" else \
            qwen2_vl_folder(Path(tmp) / "q", "2b" if args.arch == "real" else "7b", device)
        answerer = load_answerer(f"hf:local:{folder}", device=device)
        m = measure(answerer, args.views, args.size)
        name = torch.cuda.get_device_name() if device == "cuda" else "CPU"
        print(f"{args.arch} Qwen2-VL, random weights, {answerer.dtype}, on {name}")
        print(f"  prompt: {args.views} views of {args.size}x{args.size}: {m['visual_tokens']} visual tokens "
              f"({m['visual_tokens'] // args.views} per view), {m['prompt_tokens']} tokens in all")
        print(f"  prefill (1 token)        {m['prefill_s'] * 1000:9.1f} ms")
        more = max(1, m["decoded"] - 1)
        print(f"  decode, {more} more tokens  {(m['answer_s'] - m['prefill_s']) * 1000:9.1f} ms = "
              f"{(m['answer_s'] - m['prefill_s']) / more * 1000:.2f} ms/token")
        print(f"  answer of {m['decoded']} tokens     {m['answer_s'] * 1000:9.1f} ms")


if __name__ == "__main__":
    main()
