"""Tiny randomly initialised models of the REAL architectures, with tokenizers made offline, saved with
`save_pretrained` so that tests load them through the same `from_pretrained` code a user's checkpoint takes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

WORDS = """a an the is are was be of in on at to for with by from and or not no yes this that there here it
what which who where when why how many much color colour number man woman person people dog cat bird car
table chair bed sofa couch room kitchen tree sky water window door wall floor lamp tv television picture
red blue green yellow black white brown one two three left right big small photo image ? . ,""".split()
IMAGE_SIZE = 32


def _image_processor(kind: str):
    import transformers
    from transformers.image_utils import OPENAI_CLIP_MEAN, OPENAI_CLIP_STD, PILImageResampling

    def pick(name):  # transformers 5 names the PIL backends *Pil; the plain names need torchvision there
        return getattr(transformers, name + "Pil", None) or getattr(transformers, name)

    if kind == "blip":
        return pick("BlipImageProcessor")(size={"height": IMAGE_SIZE, "width": IMAGE_SIZE},
                                          resample=PILImageResampling.BICUBIC, image_mean=OPENAI_CLIP_MEAN,
                                          image_std=OPENAI_CLIP_STD)
    if kind == "clip":
        return pick("CLIPImageProcessor")(size={"shortest_edge": IMAGE_SIZE},
                                          crop_size={"height": IMAGE_SIZE, "width": IMAGE_SIZE},
                                          do_center_crop=True, resample=PILImageResampling.BICUBIC,
                                          image_mean=OPENAI_CLIP_MEAN, image_std=OPENAI_CLIP_STD)
    return pick("SiglipImageProcessor")(size={"height": IMAGE_SIZE, "width": IMAGE_SIZE},
                                        resample=PILImageResampling.BICUBIC, image_mean=[0.5] * 3,
                                        image_std=[0.5] * 3)


def make_tiny_blip2(folder: Path, seed: int = 0) -> Path:
    """A Blip2ForImageTextRetrieval with 32 query tokens like blip2-itm-vit-g, BERT tokenizer, BLIP processor."""
    from transformers import (BertTokenizerFast, Blip2Config, Blip2ForImageTextRetrieval, Blip2QFormerConfig,
                              Blip2VisionConfig)

    specials = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]"]
    pieces = specials + WORDS + list("abcdefghijklmnopqrstuvwxyz0123456789") + ["##" + c for c in
                                                                                 "abcdefghijklmnopqrstuvwxyz"]
    vocab = {}
    for tok in pieces:
        vocab.setdefault(tok, len(vocab))
    tokenizer = BertTokenizerFast(vocab=vocab, do_lower_case=True, model_max_length=64)
    tokenizer.add_special_tokens({"bos_token": "[DEC]"})  # as the real checkpoint's tokenizer
    vision = Blip2VisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                               image_size=IMAGE_SIZE, patch_size=8, initializer_range=0.02)
    qformer = Blip2QFormerConfig(vocab_size=len(tokenizer), hidden_size=32, num_hidden_layers=2,
                                 num_attention_heads=2, intermediate_size=64, max_position_embeddings=64,
                                 cross_attention_frequency=1, use_qformer_text_input=True)
    config = Blip2Config(vision_config=vision.to_dict(), qformer_config=qformer.to_dict(), num_query_tokens=32,
                         image_text_hidden_size=16)
    torch.manual_seed(seed)
    model = Blip2ForImageTextRetrieval(config).eval()
    with torch.no_grad():
        # Random init zeroes the query tokens (all 32 identical) and keeps scores near 0.5; a wider spread
        # makes scores depend visibly on image and text.
        model.query_tokens.normal_(0.0, 1.0)
        for module in (model.qformer, model.embeddings, model.itm_head, model.vision_projection,
                       model.text_projection):
            for p in module.parameters():
                if p.dim() >= 2:
                    p.normal_(0.0, 0.3)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    _image_processor("blip").save_pretrained(folder)
    return folder


def make_tiny_clip(folder: Path, seed: int = 0) -> Path:
    from tokenizers import pre_tokenizers
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizerFast

    bos, eos = "<|startoftext|>", "<|endoftext|>"
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab: dict[str, int] = {}
    for a in alphabet + [a + "</w>" for a in alphabet]:
        vocab.setdefault(a, len(vocab))
    merges = []
    for word in sorted(set(WORDS), key=lambda x: (-len(x), x)):  # deterministic merge chains, whole words win
        syms = list(word[:-1]) + [word[-1] + "</w>"]
        cur = syms[0]
        for nxt in syms[1:]:
            if (cur, nxt) not in merges:
                merges.append((cur, nxt))
            cur = cur + nxt
            vocab.setdefault(cur, len(vocab))
    vocab[bos], vocab[eos] = len(vocab), len(vocab) + 1
    tokenizer = CLIPTokenizerFast(vocab=vocab, merges=merges, bos_token=bos, eos_token=eos, unk_token=eos,
                                  pad_token=eos, model_max_length=16)
    config = CLIPConfig(
        text_config=dict(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=16, bos_token_id=tokenizer.bos_token_id,
                         eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=IMAGE_SIZE, patch_size=8),
        projection_dim=16)
    torch.manual_seed(seed)
    CLIPModel(config).eval().save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    _image_processor("clip").save_pretrained(folder)
    return folder


def make_tiny_siglip(folder: Path, seed: int = 0) -> Path:
    from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers, processors
    from tokenizers.models import Unigram
    from transformers import PreTrainedTokenizerFast, SiglipConfig, SiglipModel

    # A SentencePiece-style unigram model built with `tokenizers` (the sentencepiece package is not needed).
    specials = ["<pad>", "</s>", "<unk>"]
    pieces = [(s, 0.0) for s in specials] + [("\u2581" + w, -5.0) for w in WORDS] + [("\u2581", -8.0)]
    pieces += [(c, -10.0) for c in "abcdefghijklmnopqrstuvwxyz0123456789?.,!'-"]
    tok = Tokenizer(Unigram(pieces, unk_id=2, byte_fallback=False))
    tok.normalizer = normalizers.Sequence([normalizers.Lowercase(), normalizers.Replace(Regex(r"\s+"), " ")])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="</s>", eos_token="</s>",
                                        unk_token="<unk>", model_max_length=16, model_input_names=["input_ids"])
    config = SiglipConfig(
        text_config=dict(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=16, pad_token_id=tokenizer.pad_token_id,
                         eos_token_id=tokenizer.eos_token_id, bos_token_id=None),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=IMAGE_SIZE, patch_size=8))
    torch.manual_seed(seed)
    model = SiglipModel(config).eval()
    with torch.no_grad():  # real checkpoints: scale ~ log(117), bias ~ -12.9; keep both non-trivial
        model.logit_scale.fill_(float(np.log(10.0)))
        model.logit_bias.fill_(-2.0)
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    _image_processor("siglip").save_pretrained(folder)
    return folder


def blip2_itm_vit_g_config():
    """The architecture of Salesforce/blip2-itm-vit-g-coco (ViT-g/14 at 364 px, 12-layer Q-Former with
    cross-attention every 2nd layer, 32 queries), written in code for benchmarks with random weights."""
    from transformers import Blip2Config, Blip2QFormerConfig, Blip2VisionConfig

    vision = Blip2VisionConfig(hidden_size=1408, intermediate_size=6144, num_hidden_layers=39, num_attention_heads=16,
                               image_size=364, patch_size=14, layer_norm_eps=1e-6)
    qformer = Blip2QFormerConfig(vocab_size=30523, hidden_size=768, num_hidden_layers=12, num_attention_heads=12,
                                 intermediate_size=3072, cross_attention_frequency=2, encoder_hidden_size=1408,
                                 max_position_embeddings=512, use_qformer_text_input=True)
    return Blip2Config(vision_config=vision.to_dict(), qformer_config=qformer.to_dict(), num_query_tokens=32,
                       image_text_hidden_size=256)


# The Qwen2-VL chat template with pictures numbered ("Picture 1: ..."), as the real one does with add_vision_id.
QWEN_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id is not defined or add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
QWEN_SPECIALS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                 "<|image_pad|>", "<|video_pad|>"]
_QWEN_PRETOKENIZE = (r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*"""
                     r"""|\s*[\r\n]+|\s+(?!\S)|\s+""")


def _byte_symbols() -> list[str]:
    """GPT-2's byte -> printable character table, in byte order."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("\xa1"), ord("\xac") + 1)) + \
        list(range(ord("\xae"), ord("\xff") + 1))
    cs, n = bs[:], 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    table = dict(zip(bs, map(chr, cs)))
    return [table[b] for b in range(256)]


def make_qwen_tokenizer():
    """A byte-level BPE (256 bytes, a few merges, written in code) with Qwen's special tokens and chat template."""
    from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers
    from tokenizers.models import BPE
    from transformers import PreTrainedTokenizerFast

    vocab = {s: i for i, s in enumerate(_byte_symbols())}
    merges = [("\u0120", "t"), ("h", "e"), ("\u0120t", "he"), ("i", "n"), ("\u0120", "a"), ("r", "e"),
              ("o", "n"), ("\u0120", "i"), ("e", "r"), ("\u0120", "s")]
    for a, b in merges:
        vocab.setdefault(a + b, len(vocab))
    tok = Tokenizer(BPE(vocab=vocab, merges=merges, unk_token=None, fuse_unk=False, byte_fallback=False))
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(_QWEN_PRETOKENIZE), behavior="isolated", invert=False),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)])
    tok.decoder = decoders.ByteLevel()
    tok.add_special_tokens(QWEN_SPECIALS)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>", unk_token=None, bos_token=None,
        extra_special_tokens={"image_token": "<|image_pad|>", "video_token": "<|video_pad|>",
                              "vision_start_token": "<|vision_start|>", "vision_end_token": "<|vision_end|>"},
        model_max_length=32768, padding_side="left", chat_template=QWEN_CHAT_TEMPLATE)


EOS_ROW_SCALE = 4.0  # see make_tiny_qwen_vl


def make_tiny_qwen_vl(folder: Path, version: str = "2", seed: int = 0) -> Path:
    """A tiny Qwen2-VL (version "2") or Qwen2.5-VL ("2.5") with tokenizer and image processor, saved."""
    import transformers

    tokenizer = make_qwen_tokenizer()
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIALS}
    text = dict(vocab_size=len(tokenizer), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=4096,
                # head_dim 16: the rotary half-dimension 8 must equal sum(mrope_section)
                rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [2, 3, 3]},
                bos_token_id=ids["<|endoftext|>"], eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"])
    special = dict(image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
                   vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
                   tie_word_embeddings=False)
    if version == "2":
        config = transformers.Qwen2VLConfig(text_config=text, vision_config=dict(
            depth=2, embed_dim=32, hidden_size=64, num_heads=2, mlp_ratio=2, in_channels=3, patch_size=14,
            spatial_merge_size=2, temporal_patch_size=2), **special)
        model_class = transformers.Qwen2VLForConditionalGeneration
    else:
        config = transformers.Qwen2_5_VLConfig(text_config=text, vision_config=dict(
            depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64, in_channels=3,
            patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112, fullatt_block_indexes=[1],
            tokens_per_second=2), **special)
        model_class = transformers.Qwen2_5_VLForConditionalGeneration
    torch.manual_seed(seed)
    model = model_class(config).eval()
    # A random model would rarely pick <|im_end|> and so write all MAX_NEW_TOKENS (128) tokens of every answer,
    # most of a test's time; a longer <|im_end|> row of the head makes its greedy answers end after a few tokens
    # (5 or 6 for Qwen2-VL, about 40 for Qwen2.5-VL), as a real VLM's short answers do.
    with torch.no_grad():
        model.lm_head.weight[ids["<|im_end|>"]] *= EOS_ROW_SCALE
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    try:  # transformers 5: the PIL backend (the plain class imports torchvision)
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil as Proc
    except ImportError:
        from transformers import Qwen2VLImageProcessor as Proc
    Proc(size={"shortest_edge": 28 * 28, "longest_edge": 28 * 28 * 1280}, patch_size=14, temporal_patch_size=2,
         merge_size=2).save_pretrained(folder)
    return folder


VQA_COLOURS = {"red": (220, 30, 30), "green": (30, 200, 40), "blue": (30, 60, 230), "yellow": (235, 220, 30)}


def make_vqav2(root: Path, split: str = "train", n_images: int = 48, seed: int = 0) -> Path:
    """A VQAv2-format dataset of coloured shapes (a circle or a square) with VQAv2's structure: five questions per
    image, question texts shared across images ("is there a red shape?" is asked of every red image, "what colour
    is the circle?" of every circle), one of them generic ("what is in the picture?"). Files named and laid out
    as the official ones."""
    import cv2

    from .images import write_image
    from .store import write_json

    rng = np.random.default_rng(seed)
    images = root / f"{split}2014"
    images.mkdir(parents=True, exist_ok=True)
    questions, annotations = [], []
    names = list(VQA_COLOURS)
    for image_id in range(1, n_images + 1):
        colour = names[(image_id - 1) % len(names)]
        canvas = np.full((48, 48, 3), 245, np.uint8)
        centre = tuple(int(v) for v in rng.integers(14, 34, 2))
        shape = "circle" if image_id % 2 else "square"
        side = "left" if centre[0] < 24 else "right"
        if image_id % 2:
            cv2.circle(canvas, centre, int(rng.integers(9, 14)), VQA_COLOURS[colour], -1)
        else:
            half = int(rng.integers(8, 13))
            cv2.rectangle(canvas, (centre[0] - half, centre[1] - half), (centre[0] + half, centre[1] + half),
                          VQA_COLOURS[colour], -1)
        write_image(images / f"COCO_{split}2014_{image_id:012d}.jpg", canvas)
        for k, (text, answer) in enumerate([(f"is there a {colour} shape?", "yes"),
                                            (f"what colour is the {shape}?", colour),
                                            (f"is the {shape} {colour}?", "yes"),
                                            (f"is the {colour} {shape} on the {side}?", "yes"),
                                            ("what is in the picture?", "a shape")]):
            qid = image_id * 10 + k
            questions.append({"image_id": image_id, "question": text, "question_id": qid})
            annotations.append({"question_id": qid, "image_id": image_id, "multiple_choice_answer": answer,
                                "answers": [{"answer": answer, "answer_id": 1}]})
    write_json(root / f"v2_OpenEnded_mscoco_{split}_questions.json", {"questions": questions})
    write_json(root / f"v2_mscoco_{split}_annotations.json", {"annotations": annotations})
    return root


def make_real_size_blip2(folder: Path, dtype=None, seed: int = 0) -> Path:
    """The blip2-itm-vit-g-coco architecture with random weights (for benchmarks), the tiny test tokenizer
    (its ids lie within the real vocabulary) and the real 364 px image processing, saved."""
    from transformers import Blip2ForImageTextRetrieval

    tiny = make_tiny_blip2(folder / "_tokenizer_source")
    torch.manual_seed(seed)
    model = Blip2ForImageTextRetrieval(blip2_itm_vit_g_config())
    (model.to(dtype) if dtype is not None else model).save_pretrained(folder)
    from transformers import AutoTokenizer

    AutoTokenizer.from_pretrained(tiny).save_pretrained(folder)
    processor = _image_processor("blip")
    processor.size = {"height": 364, "width": 364}
    processor.save_pretrained(folder)
    return folder
