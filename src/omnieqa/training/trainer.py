"""LoRA fine-tuning of BLIP-2 ITM for question-conditioned relevance, the paper's recipe by default.

Per batch of B (image, question) pairs the vision encoder runs once per image without gradients (it is frozen);
the B x B Q-Former passes that give the score matrix are chunked so memory stays bounded, with the loss's
gradient carried back chunk by chunk: a first pass without gradients gives the scores and dLoss/dScores, a
second pass per chunk backpropagates exactly that gradient (the same dropout masks are drawn in both passes).
LoRA (r 16, alpha 32) sits on every Q-Former attention and feed-forward linear; the ITM head is trained fully;
vision encoder and query tokens stay frozen. AdamW 1e-4, batch 16, 10 epochs, 10% linear warm-up then cosine,
bf16 autocast on a GPU (the frozen vision encoder runs under it too, as LAVIS runs a frozen ViT-g in half
precision: it is the heaviest part, and no gradient passes through it), gradient accumulation, a fixed seed.
An epoch is `len(train) // (batch_size * grad_accum)` optimizer steps; fewer training pairs than one step
(batch_size * grad_accum) is an error, never a silently untrained adapter.

Written as it goes into the output folder: `metrics.jsonl` (loss and learning rate per step, validation per
epoch: recall@1 of the right image among the batch and the mean match probability of positive and negative
pairs, where a question's positives are the pairs of its own image and those with the same question text, as in
the loss, and its negatives the pairs of other images with other questions; VQAv2 asks about five questions
of each image, so a validation batch repeats images), `checkpoints/step-NNNNNN/` every `checkpoint_every` steps (adapter, optimizer, scheduler, position in
the data order), from which a restart resumes exactly, and finally `adapter/`, which
`blip2:<base>+local:<out>/adapter` loads for selection.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from ..errors import OmniEQAError
from ..images import read_image
from ..store import append_jsonl, remove_orphans, replacing_folder
from ..models.base import batches, pick_device
from ..models.blip2 import DEFAULT_CHECKPOINT, itm_logits, lavis_text
from ..models.hub import load_pretrained
from ..models.preprocess import ImageTransform
from ..progress import progress_bar
from .lora import lora_config
from .loss import positives, supcon_itm_loss


class TrainingError(OmniEQAError, ValueError):
    """Training data or settings that cannot make a single optimizer step."""


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    base: str = DEFAULT_CHECKPOINT
    lr: float = Field(1e-4, gt=0)
    batch_size: int = Field(16, ge=2)
    epochs: int = Field(10, ge=1)
    warmup: float = Field(0.1, ge=0, lt=1)
    grad_accum: int = Field(1, ge=1)
    lora_r: int = 16
    lora_alpha: int = 32
    seed: int = 1234
    qformer_chunk: int = Field(64, ge=1, description="image-question pairs per Q-Former pass")
    checkpoint_every: int = Field(500, ge=1, description="optimizer steps between checkpoints")
    val_fraction: float = Field(0.05, ge=0, lt=1, description="share of images held out for validation")
    max_steps: int | None = Field(None, description="stop after this many optimizer steps (a trial)")


@dataclass(frozen=True)
class Example:
    image: Path
    question: str


def split_by_image(examples: Sequence[Example], fraction: float, seed: int) -> tuple[list[Example], list[Example]]:
    """Hold out a share of the images (with all their questions) for validation."""
    images = sorted({str(e.image) for e in examples})
    rng = random.Random(seed)
    held = set(rng.sample(images, int(round(len(images) * fraction)))) if fraction else set()
    return [e for e in examples if str(e.image) not in held], [e for e in examples if str(e.image) in held]


def validation_positives(images: Sequence[str], questions: Sequence[str]) -> torch.Tensor:
    """(B, B) bool: pairs i and j show the same image or ask the same question text (the loss' positives)."""
    ids = {image: i for i, image in enumerate(dict.fromkeys(images))}
    codes = torch.tensor([ids[image] for image in images])
    return (codes[:, None] == codes[None, :]) | positives(questions)


def validation_counts(logits: torch.Tensor, images: Sequence[str], questions: Sequence[str]
                      ) -> tuple[int, torch.Tensor, torch.Tensor]:
    """One validation batch from its (B, B, 2) ITM logits (rows images, columns questions): the number of
    questions whose top-scoring row is a positive (recall@1 hits; rows of one image tie, and any of them is
    right), and the match probabilities of the positive and of the negative pairs (1-d)."""
    scores = logits[..., 1] - logits[..., 0]
    probability = logits.softmax(-1)[..., 1]
    m = validation_positives(images, questions).to(logits.device)
    best = scores.argmax(dim=0)  # for each question (column), the top image
    hits = int(m[best, torch.arange(len(questions), device=logits.device)].sum())
    return hits, probability[m], probability[~m]


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The data order of an epoch: a permutation fixed by (seed, epoch), so a restart sees the same order."""
    return torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1000 + epoch)).tolist()


def cosine_with_warmup(step: int, total: int, warmup: int) -> float:
    if step < warmup:
        return (step + 1) / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


class Trainer:
    """See the module docstring. `examples`: training pairs; validation is split off by image."""

    def __init__(self, config: TrainConfig, examples: Sequence[Example], out: str | Path, device=None,
                 show_progress: bool = True):
        from peft import get_peft_model
        from transformers import AutoImageProcessor, AutoTokenizer, Blip2ForImageTextRetrieval

        self.config, self.out, self.show_progress = config, Path(out), show_progress
        self.device = pick_device(device)
        torch.manual_seed(config.seed)
        base = load_pretrained(Blip2ForImageTextRetrieval, config.base)
        self.model = get_peft_model(base, lora_config(config.lora_r, config.lora_alpha)).to(self.device)
        self.inner = self.model.get_base_model()
        self.tokenizer = load_pretrained(AutoTokenizer, config.base)
        self.transform = ImageTransform.from_processor(load_pretrained(AutoImageProcessor, config.base))
        self.train_set, self.val_set = split_by_image(list(examples), config.val_fraction, config.seed)
        per_step = config.batch_size * config.grad_accum
        if len(self.train_set) < per_step:
            raise TrainingError(f"{len(self.train_set)} training pairs are fewer than one optimizer step of "
                                f"batch_size x grad_accum = {config.batch_size} x {config.grad_accum} = {per_step}; "
                                "lower --batch-size or --grad-accum, or give more data")
        self.steps_per_epoch = len(self.train_set) // (config.batch_size * config.grad_accum)
        self.total_steps = self.steps_per_epoch * config.epochs
        if config.max_steps:
            self.total_steps = min(self.total_steps, config.max_steps)
        trainable = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(trainable, lr=config.lr)
        warmup = int(round(config.warmup * self.steps_per_epoch * config.epochs))
        total = self.steps_per_epoch * config.epochs
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: cosine_with_warmup(s, total, warmup))
        self.step = 0
        self.autocast = torch.autocast("cuda", dtype=torch.bfloat16) if self.device.type == "cuda" else \
            torch.autocast("cpu", enabled=False)

    # -- data ------------------------------------------------------------------------------------------------
    def _pixels(self, batch: Sequence[Example]) -> torch.Tensor:
        return self.transform([read_image(e.image) for e in batch], self.device)

    def _vision(self, batch: Sequence[Example]) -> torch.Tensor:
        """The frozen vision encoder's states of a batch, without gradients, under the training autocast."""
        with torch.no_grad(), self.autocast:
            return self.inner.vision_model(pixel_values=self._pixels(batch)).last_hidden_state

    def _tokens(self, batch: Sequence[Example]):
        tokens = self.tokenizer([lavis_text(e.question) for e in batch], padding="longest", truncation=True,
                                max_length=32, return_tensors="pt", return_token_type_ids=False)
        return tokens["input_ids"].to(self.device), tokens["attention_mask"].to(self.device)

    # -- the score matrix ------------------------------------------------------------------------------------
    def _pairs(self, b: int) -> torch.Tensor:
        """(B * B, 2) (image, question) index pairs, row-major: pair n is image n // B with question n % B."""
        return torch.cartesian_prod(torch.arange(b), torch.arange(b)).to(self.device)

    def _pair_logits(self, vision, ids, mask, pairs: torch.Tensor, chunk_seed: int) -> torch.Tensor:
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(chunk_seed)  # the same dropout masks in the no-grad and the grad pass
            with self.autocast:
                return itm_logits(self.inner, vision[pairs[:, 0]], ids[pairs[:, 1]], mask[pairs[:, 1]]).float()

    def logits_matrix(self, vision, ids, mask, seed: int) -> torch.Tensor:
        """(B, B, 2) ITM logits without gradients, in chunks of `qformer_chunk` pairs."""
        b = vision.shape[0]
        pairs = self._pairs(b)
        out = torch.empty(b * b, 2, device=self.device)
        with torch.no_grad():
            for n, chunk in enumerate(batches(b * b, self.config.qformer_chunk)):
                out[chunk] = self._pair_logits(vision, ids, mask, pairs[chunk], seed + n)
        return out.view(b, b, 2)

    def train_batch(self, batch: Sequence[Example], seed: int, scale: float) -> float:
        """Accumulate the gradient of one batch's loss (times `scale`); returns the loss."""
        vision = self._vision(batch)
        ids, mask = self._tokens(batch)
        logits = self.logits_matrix(vision, ids, mask, seed)
        scores = (logits[..., 1] - logits[..., 0]).requires_grad_(True)
        loss = supcon_itm_loss(scores, [e.question for e in batch])
        (loss * scale).backward()
        grad = scores.grad.reshape(-1)
        pairs = self._pairs(len(batch))
        for n, chunk in enumerate(batches(len(batch) ** 2, self.config.qformer_chunk)):
            pair_logits = self._pair_logits(vision, ids, mask, pairs[chunk], seed + n)
            ((pair_logits[:, 1] - pair_logits[:, 0]) * grad[chunk]).sum().backward()
        return float(loss.detach())

    # -- checkpoints -----------------------------------------------------------------------------------------
    def _checkpoint_dir(self, step: int) -> Path:
        return self.out / "checkpoints" / f"step-{step:06d}"

    def save_checkpoint(self) -> Path:
        final = self._checkpoint_dir(self.step)
        with replacing_folder(final) as tmp:
            self.model.save_pretrained(tmp / "adapter")
            torch.save({"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                        "step": self.step}, tmp / "state.pt")
        return final

    def resume(self) -> bool:
        """Load the newest complete checkpoint, if any."""
        from peft import set_peft_model_state_dict
        from safetensors.torch import load_file

        folder = self.out / "checkpoints"
        remove_orphans(folder)  # what a killed run was writing
        found = sorted(p for p in folder.glob("step-*") if (p / "state.pt").is_file()) if folder.is_dir() else []
        if not found:
            return False
        latest = found[-1]
        set_peft_model_state_dict(self.model, load_file(str(latest / "adapter" / "adapter_model.safetensors")))
        state = torch.load(latest / "state.pt", map_location=self.device, weights_only=False)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        return True

    def _log(self, entry: dict) -> None:
        append_jsonl(self.out / "metrics.jsonl", entry)

    # -- validation ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> dict:
        """Recall@1 of the right image for each question among its batch, and mean match probability of positive
        and negative pairs, over the held-out images (see `validation_counts`)."""
        if len(self.val_set) < 2:
            return {}
        self.model.eval()
        hits = total = 0
        pos, neg = [], []
        size = self.config.batch_size
        for start in range(0, len(self.val_set) - 1, size):
            batch = self.val_set[start:start + size]
            if len(batch) < 2:
                break
            logits = self.logits_matrix(self._vision(batch), *self._tokens(batch), seed=0)
            batch_hits, batch_pos, batch_neg = validation_counts(logits, [str(e.image) for e in batch],
                                                                 [e.question for e in batch])
            hits += batch_hits
            total += len(batch)
            pos.append(batch_pos)
            neg.append(batch_neg)
        self.model.train()
        negatives = torch.cat(neg)
        return {"val_recall@1": hits / total, "val_p_positive": float(torch.cat(pos).mean()),
                "val_p_negative": float(negatives.mean()) if negatives.numel() else None}

    # -- the loop --------------------------------------------------------------------------------------------
    def fit(self, stop_after: int | None = None) -> Path:
        """Train (resuming from the newest checkpoint); returns the adapter folder. `stop_after`: stop once this
        many optimizer steps are done in this call, as a kill would (for tests and trials)."""
        resumed = self.resume()
        cfg = self.config
        self.model.train()
        per_step = cfg.batch_size * cfg.grad_accum
        done_here = 0
        if not resumed:
            self._log({"epoch": 0, **self.validate()})
        last: dict = {}
        bar = progress_bar(range(self.step, self.total_steps), self.total_steps - self.step, "training",
                           enabled=self.show_progress,
                           status=lambda: f"loss {last.get('loss', float('nan')):.4f} lr {last.get('lr', 0):.2e}")
        for step in bar:
            epoch, within = divmod(step, self.steps_per_epoch)
            order = epoch_order(len(self.train_set), cfg.seed, epoch)
            losses = []
            for micro in range(cfg.grad_accum):
                start = within * per_step + micro * cfg.batch_size
                batch = [self.train_set[i] for i in order[start:start + cfg.batch_size]]
                losses.append(self.train_batch(batch, seed=cfg.seed + 7919 * (step * cfg.grad_accum + micro),
                                               scale=1.0 / cfg.grad_accum))
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            lr = self.scheduler.get_last_lr()[0]
            self.scheduler.step()
            self.step = step + 1
            last.update(loss=float(np.mean(losses)), lr=lr)
            self._log({"step": self.step, "epoch": epoch, **last})
            if self.step % self.steps_per_epoch == 0:
                self._log({"epoch": self.step // self.steps_per_epoch, **self.validate()})
            if self.step % cfg.checkpoint_every == 0 or self.step == self.total_steps:
                self.save_checkpoint()
            done_here += 1
            if stop_after is not None and done_here >= stop_after:
                return self._checkpoint_dir(self.step) / "adapter"
        adapter = self.out / "adapter"
        with replacing_folder(adapter) as tmp:
            self.model.save_pretrained(tmp)
        return adapter
