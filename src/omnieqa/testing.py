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
