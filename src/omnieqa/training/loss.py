"""The paper's supervised contrastive ITM loss.

For a batch of B (image, question) pairs, s_ij = l_match - l_mismatch is the ITM score of image i and question j,
and M_ij = 1 where the question texts of pairs i and j are identical. Image to text:

    L_i2t = -1/B sum_i log( sum_j M_ij exp(s_ij) / sum_j exp(s_ij) )

text to image is the same over the columns, and the loss is their mean.
"""

from __future__ import annotations

from typing import Sequence

import torch


def positives(questions: Sequence[str]) -> torch.Tensor:
    """(B, B) bool: M_ij = questions i and j are the same text."""
    ids = {q: i for i, q in enumerate(dict.fromkeys(questions))}
    codes = torch.tensor([ids[q] for q in questions])
    return codes[:, None] == codes[None, :]


def supcon_itm_loss(scores: torch.Tensor, questions: Sequence[str]) -> torch.Tensor:
    """Scalar loss of a (B, B) score matrix (rows images, columns questions); log-sum-exp throughout."""
    if scores.ndim != 2 or scores.shape[0] != scores.shape[1] or scores.shape[0] != len(questions):
        raise ValueError(f"scores must be (B, B) for B = {len(questions)} questions, got {tuple(scores.shape)}")
    mask = positives(questions).to(scores.device)
    masked = scores.masked_fill(~mask, float("-inf"))
    i2t = torch.logsumexp(scores, dim=1) - torch.logsumexp(masked, dim=1)
    t2i = torch.logsumexp(scores, dim=0) - torch.logsumexp(masked, dim=0)
    return (i2t.mean() + t2i.mean()) / 2
