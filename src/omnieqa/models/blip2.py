"""BLIP-2 image-text matching (ITM) relevance on transformers' `Blip2ForImageTextRetrieval`, as in LAVIS.

Split so the vision encoder runs once per view:
- `encode`: pixels -> ViT-g vision states (N, 677, 1408) at 364 px, kept in fp16 on a GPU; plus the view embedding,
  the mean of the 32 query outputs of an image-only Q-Former pass (N, 768), as the paper's diversity embedding,
  and the same pass's ITC features (N, 32, 256), kept by the memory so a shortlist costs no pass per question;
- `score`: per question only the Q-Former and the ITM head run over the kept states, in chunks of views. With a
  `shortlist` of N, BLIP-2's two-stage retrieval: the contrastive (ITC) similarity ranks every view (the max over
  the 32 query features against the question's, as `Blip2ForImageTextRetrieval` computes with
  `use_image_text_matching_head=False`) and ITM runs on the N best only. ITC needs no Q-Former pass per
  question and view, so a question over 20k views costs the ITM of N views plus one matrix product.
Only the vision encoder runs in the vision dtype (fp16 on a GPU, as LAVIS runs it): everything after it (query
tokens, Q-Former, text embeddings, layer norms, ITM head, projections) is loaded and kept in fp32, and the vision
states are cast up before they enter the Q-Former, so `matmul_precision="highest"` is LAVIS's exact fp32. ITM logits are the mean of the ITM head over the 32 query outputs; the score is
  l_match - l_mismatch and the probability softmax(l)[match].

Text follows LAVIS's caption processor: lower case, `.!"()*#:;~` replaced by spaces, white space collapsed,
at most 50 words, at most 32 tokens. The question is tokenised without the `<image>` query placeholders and the
32 query positions are prepended here, so the model's `image_token_index` slicing (which silently drops the first
32 text tokens when a checkpoint sets it but the text has no placeholders) never applies.
"""

from __future__ import annotations

import re
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from .base import Features, Scores, batches, l2_normalise, pick_device
from .hub import ModelLoadError, adapter_identity, checkpoint_identity, load_pretrained
from .preprocess import ImageTransform
from .spec import DEFAULT_CHECKPOINT, Source

FEATURE_FORMAT = 2  # the version of what `encode` returns; bump it when that changes, so old memories rebuild
MAX_TEXT_TOKENS = 32
MAX_WORDS = 50
_STRIP = re.compile(r"([.!\"()*#:;~])")


def lavis_text(question: str) -> str:
    """LAVIS `BlipCaptionProcessor.pre_caption`."""
    text = _STRIP.sub(" ", question.lower())
    text = re.sub(r"\s{2,}", " ", text).rstrip("\n").strip(" ")
    words = text.split(" ")
    return " ".join(words[:MAX_WORDS]) if len(words) > MAX_WORDS else text


@contextmanager
def float32_matmul_precision(precision: str):
    """torch.set_float32_matmul_precision for the duration of a block only."""
    previous = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision(precision)
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(previous)


def query_outputs(model, vision: torch.Tensor) -> torch.Tensor:
    """(N, 32, Dq) outputs of an image-only Q-Former pass over kept vision states (N, S, Dv)."""
    dtype = model.query_tokens.dtype
    vision = vision.to(dtype)
    return model.qformer(query_embeds=model.query_tokens.expand(vision.shape[0], -1, -1),
                         encoder_hidden_states=vision,
                         encoder_attention_mask=torch.ones(vision.shape[:-1], dtype=torch.long,
                                                           device=vision.device)).last_hidden_state


def projected_queries(model, queries: torch.Tensor) -> torch.Tensor:
    """(N, 32, Dp) normalised `vision_projection` of image-only query outputs (N, 32, Dq)."""
    queries = queries.to(model.vision_projection.weight.dtype)
    return torch.nn.functional.normalize(model.vision_projection(queries), dim=-1)


def itc_text_features(model, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """(Q, Dp) normalised ITC features of tokenised questions: the text-only Q-Former's first token through
    `text_projection`."""
    device = model.query_tokens.device
    hidden = model.qformer(query_embeds=model.embeddings(input_ids=input_ids.to(device)), query_length=0,
                           attention_mask=attention_mask.to(device)).last_hidden_state
    first = hidden[:, 0, :].to(model.text_projection.weight.dtype)
    return torch.nn.functional.normalize(model.text_projection(first), dim=-1)


def itc_similarity(image: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
    """(Q, N) ITC similarity: for each question (Q, Dp) the max over a view's query features (N, 32, Dp)."""
    return torch.einsum("nkd,qd->qnk", image.to(text.dtype), text).amax(dim=-1)


def shortlist_of(similarity: torch.Tensor, n: int) -> torch.Tensor:
    """(Q, n) indices of each question's n most similar views, in view order (ties by the lower index)."""
    order = torch.sort(-similarity, dim=1, stable=True).indices[:, :n]
    return order.sort(dim=1).values


def itm_logits(model, vision: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> torch.Tensor:
    """(N, 2) ITM logits of N (kept vision states, text) pairs, as `Blip2ForImageTextRetrieval.forward` with
    `use_image_text_matching_head=True` computes them; text (N, L) or (1, L), broadcast over the views."""
    n, num_query = vision.shape[0], model.config.num_query_tokens
    device = vision.device
    vision = vision.to(model.query_tokens.dtype)
    input_ids = input_ids.to(device).expand(n, -1)
    attention_mask = attention_mask.to(device).expand(n, -1)
    embeds = model.embeddings(input_ids=input_ids, query_embeds=model.query_tokens.expand(n, -1, -1))
    mask = torch.cat([torch.ones(n, num_query, dtype=attention_mask.dtype, device=device), attention_mask], dim=1)
    hidden = model.qformer(query_embeds=embeds, query_length=num_query, attention_mask=mask,
                           encoder_hidden_states=vision,
                           encoder_attention_mask=torch.ones(vision.shape[:-1], dtype=torch.long,
                                                             device=device)).last_hidden_state
    head = model.itm_head
    return head(hidden[:, :num_query].to(head.weight.dtype)).mean(dim=1).float()


class Blip2Relevance:
    """Relevance model `blip2:<source>[+local:<LoRA adapter folder>]` (`spec.Source`)."""

    feature_keys = ("vision", "embedding", "itc")
    state_keys = ("vision",)
    embedding_key = "embedding"
    has_probability = True
    redundancy = None  # MMR weighs the cosine of the Q-Former embeddings, as the paper does

    def __init__(self, source: str = DEFAULT_CHECKPOINT, adapter: str | None = None, device=None,
                 dtype: torch.dtype | None = None, encode_batch: int | None = None, score_batch: int | None = None,
                 matmul_precision: str | None = None):
        from transformers import AutoImageProcessor, AutoTokenizer, Blip2ForImageTextRetrieval

        self.device = pick_device(device)
        on_gpu = self.device.type == "cuda"
        # `dtype` is the vision encoder's (fp16 on a GPU as LAVIS runs it); the rest stays fp32 (module docstring).
        self.dtype = dtype or (torch.float16 if on_gpu else torch.float32)
        self.source, self.adapter = source, adapter
        self.spec = f"blip2:{Source.loaded(source)}" + (f"+local:{adapter}" if adapter else "")
        # Loaded in fp32 and only the vision encoder cast: loading in fp16 would round the fp32 parts' weights.
        model = load_pretrained(Blip2ForImageTextRetrieval, source, dtype=torch.float32)
        model.vision_model.to(self.dtype)
        if adapter:
            from peft import PeftModel

            if not Path(adapter).is_dir():
                raise ModelLoadError(f"LoRA adapter folder not found: {adapter} (the part of the spec after '+')")
            # LoRA layers are injected in place; the base model's submodules then run the adapted Q-Former.
            model = PeftModel.from_pretrained(model, adapter).get_base_model()
        self.model = model.to(self.device).eval()
        self.tokenizer = load_pretrained(AutoTokenizer, source)
        self.transform = ImageTransform.from_processor(load_pretrained(AutoImageProcessor, source))
        self.encode_batch = encode_batch or (64 if on_gpu else 16)
        self.score_batch = score_batch or self._score_batch_for_memory()
        # "high" lets the fp32 Q-Former's matmuls use TF32 tensor cores on a GPU: several times faster per
        # question, scores within ~1e-3 of full fp32; "highest" is LAVIS's exact fp32.
        self.matmul_precision = matmul_precision or ("high" if on_gpu else "highest")
        self._weights = {**checkpoint_identity(source, getattr(model.config, "_commit_hash", None)),
                         "adapter": adapter_identity(adapter)}

    def describe(self) -> dict:
        return {"kind": "blip2", "weights": self._weights, "dtype": str(self.dtype).removeprefix("torch."),
                "device": self.device.type, "feature_format": FEATURE_FORMAT,
                "scoring": {"matmul_precision": self.matmul_precision}}

    def _score_batch_for_memory(self) -> int:
        """Views per Q-Former chunk: on a GPU, what a quarter of the free memory holds at about 16 MB of fp32
        activations per view-question pair (real-size Q-Former, 677 vision tokens); 64 on the CPU."""
        if self.device.type != "cuda":
            return 64
        free, _ = torch.cuda.mem_get_info(self.device)
        return int(min(1024, max(16, free // 4 // (16 << 20))))

    @torch.inference_mode()
    def encode(self, views: Sequence[np.ndarray]) -> Features:
        """{"vision": (N, S, Dv) in the vision dtype, "embedding": (N, Dq) float32, "itc": (N, 32, Dp) float32},
        on CPU."""
        states, embeddings, itc = [], [], []
        for chunk in batches(len(views), self.encode_batch):
            pixels = self.transform(views[chunk], self.device, self.dtype)
            vision = self.model.vision_model(pixel_values=pixels).last_hidden_state
            queries = query_outputs(self.model, vision)
            embeddings.append(queries.mean(dim=1).float().cpu())
            itc.append(projected_queries(self.model, queries).float().cpu())
            states.append(vision.cpu())
        return {"vision": torch.cat(states), "embedding": torch.cat(embeddings), "itc": torch.cat(itc)}

    def tokenize(self, questions: Sequence[str]) -> dict[str, torch.Tensor]:
        return self.tokenizer([lavis_text(q) for q in questions], padding="longest", truncation=True,
                              max_length=MAX_TEXT_TOKENS, return_tensors="pt", return_token_type_ids=False)

    def prepare(self, features: Features) -> Features:
        """Features placed for repeated scoring: vision states (and ITC features, if any) on the model's device."""
        return {**features, **{k: features[k].to(self.device) for k in ("vision", "itc") if k in features}}

    @torch.inference_mode()
    def score(self, features: Features, questions: Sequence[str], shortlist: int | None = None) -> Scores:
        """(Q, N) ITM scores of the views' features; with `shortlist` < N, ITM only on each question's `shortlist`
        views of highest ITC similarity: the others get probability 0 and score -inf, and a shortlisted view's
        probability is at least the smallest positive float32, so no view outside is ever preferred to one in."""
        with float32_matmul_precision(self.matmul_precision):
            n = features["vision"].shape[0] if "vision" in features else features["itc"].shape[0]
            if shortlist is None or shortlist >= n:
                return self._score(features, questions)
            return self._score_shortlist(features, questions, shortlist)

    def _question_tokens(self, tokens: dict[str, torch.Tensor], q: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = tokens["input_ids"][q:q + 1, : int(tokens["attention_mask"][q].sum())]
        return ids, torch.ones_like(ids)

    def _itm(self, vision, ids: torch.Tensor, mask: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 2) ITM logits of one question against vision states (N, S, Dv: a tensor on any device, or rows
        memory-mapped, `omnieqa.growth.PartedRows`), or against their `rows` only, in chunks of `score_batch`
        (so only a chunk of states is ever gathered and moved)."""
        n = vision.shape[0] if rows is None else rows.shape[0]
        logits = torch.empty(n, 2)
        for chunk in batches(n, self.score_batch):
            states = vision[chunk] if rows is None else vision[rows[chunk]]
            logits[chunk] = itm_logits(self.model, states.to(self.device), ids, mask).cpu()
        return logits

    def _score(self, features: Features, questions: Sequence[str]) -> Scores:
        vision = features["vision"]
        tokens = self.tokenize(questions)
        logits = torch.stack([self._itm(vision, *self._question_tokens(tokens, q)) for q in range(len(questions))])
        score = (logits[..., 1] - logits[..., 0]).numpy()
        probability = logits.softmax(dim=-1)[..., 1].numpy()
        return Scores(score=score, probability=probability)

    @torch.inference_mode()
    def itc(self, features: Features, questions: Sequence[str]) -> np.ndarray:
        """(Q, N) ITC similarity of the questions to the views (their `features["itc"]`)."""
        tokens = self.tokenize(questions)
        text = itc_text_features(self.model, tokens["input_ids"], tokens["attention_mask"])
        return itc_similarity(features["itc"].to(self.device), text).float().cpu().numpy()

    def _score_shortlist(self, features: Features, questions: Sequence[str], n: int) -> Scores:
        similarity = torch.from_numpy(self.itc(features, questions))
        picked = shortlist_of(similarity, n)
        tokens = self.tokenize(questions)
        score = np.full(tuple(similarity.shape), -np.inf, dtype=np.float32)
        probability = np.zeros(tuple(similarity.shape), dtype=np.float32)
        for q in range(len(questions)):
            rows = picked[q]
            logits = self._itm(features["vision"], *self._question_tokens(tokens, q), rows=rows)
            score[q, rows.numpy()] = (logits[:, 1] - logits[:, 0]).numpy()
            p = logits.softmax(dim=-1)[:, 1].numpy()
            probability[q, rows.numpy()] = np.maximum(p, np.finfo(np.float32).tiny)
        return Scores(score=score, probability=probability)

    def embed(self, features: Features) -> np.ndarray:
        return l2_normalise(features["embedding"]).numpy()
