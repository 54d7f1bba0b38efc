"""Answer latency of the local transformers answerer: five 512x512 views and OpenEQA's prompt.

    python benchmarks/answer_latency.py --arch real     # Qwen2-VL-2B architecture, random weights (GPU)
    python benchmarks/answer_latency.py --arch tiny     # the test suite's tiny Qwen2-VL (CPU)

Prints the visual tokens per view and in all, prefill time (generating one token) and decode time per token
(up to 128 greedy tokens; the count actually decoded is printed, since random weights may stop early), median of
3 runs.
The model is saved and loaded back through `hf:<folder>`, the code path a real checkpoint takes.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def qwen2_vl_2b_folder(folder: Path) -> Path:
    """The Qwen2-VL-2B-Instruct architecture (config written here) with random weights and the tiny tokenizer
    (the special-token ids are mapped onto it; text ids stay within the model's vocabulary)."""
    import transformers

    from omnieqa.testing import QWEN_SPECIALS, make_qwen_tokenizer

    tokenizer = make_qwen_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIALS}
    config = transformers.Qwen2VLConfig(
        text_config=dict(vocab_size=151936, hidden_size=1536, intermediate_size=8960, num_hidden_layers=28,
                         num_attention_heads=12, num_key_value_heads=2, max_position_embeddings=32768,
                         rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [16, 24, 24]},
                         bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"],
                         pad_token_id=ids["<|endoftext|>"]),
        vision_config=dict(depth=32, embed_dim=1280, hidden_size=1536, num_heads=16, mlp_ratio=4, in_channels=3,
                           patch_size=14, spatial_merge_size=2, temporal_patch_size=2),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=True)
    torch.manual_seed(0)
    model = transformers.Qwen2VLForConditionalGeneration(config).to(torch.bfloat16)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    Qwen2VLImageProcessorPil(size={"shortest_edge": 56 * 56, "longest_edge": 28 * 28 * 1280}, patch_size=14,
                             temporal_patch_size=2, merge_size=2).save_pretrained(folder)
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", choices=["real", "tiny"], default="real")
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--size", type=int, default=512)
    args = parser.parse_args()
    from transformers.utils import logging as hf_logging

    from omnieqa.answer import Prompt, load_answerer
    from omnieqa.testing import make_tiny_qwen_vl

    hf_logging.disable_progress_bar()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    with tempfile.TemporaryDirectory() as tmp:
        folder = qwen2_vl_2b_folder(Path(tmp) / "q") if args.arch == "real" else make_tiny_qwen_vl(Path(tmp) / "q")
        answerer = load_answerer(f"hf:{folder}", device=device)
        rng = np.random.default_rng(0)
        views = [rng.integers(0, 256, (args.size, args.size, 3), dtype=np.uint8) for _ in range(args.views)]
        parts = Prompt.named("gpt4v").parts("Where did I leave the blue mug?", views)
        inputs = answerer.inputs(parts)
        pad = answerer.processor.tokenizer.convert_tokens_to_ids("<|image_pad|>")
        visual = int((inputs["input_ids"] == pad).sum())

        def sync():
            if device == "cuda":
                torch.cuda.synchronize()

        def timed(tokens: int) -> tuple[float, int]:
            sync()
            start = time.perf_counter()
            answer = answerer.complete(parts, max_new_tokens=tokens)
            sync()
            return time.perf_counter() - start, answer.completion_tokens

        timed(2)
        prefill = statistics.median(timed(1)[0] for _ in range(3))
        runs = [timed(128) for _ in range(3)]
        full = statistics.median(t for t, _ in runs)
        decoded = runs[0][1]
        name = torch.cuda.get_device_name() if device == "cuda" else "CPU"
        print(f"{args.arch} Qwen2-VL, random weights, {answerer.dtype}, on {name}")
        print(f"  prompt: {args.views} views of {args.size}x{args.size}: {visual} visual tokens "
              f"({visual // args.views} per view), {inputs['input_ids'].shape[1]} tokens in all")
        print(f"  prefill (1 token)        {prefill * 1000:9.1f} ms")
        more = max(1, decoded - 1)
        print(f"  decode, {more} more tokens  {(full - prefill) * 1000:9.1f} ms = "
              f"{(full - prefill) / more * 1000:.2f} ms/token")
        print(f"  answer of {decoded} tokens     {full * 1000:9.1f} ms")


if __name__ == "__main__":
    main()
