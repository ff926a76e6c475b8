"""The reward-learning losses as pure functions of tensors (equation numbers: the paper's).

Shapes: B = batch, H = segment length, D = embedding size. Any extra leading axes (the
ensemble's members, say) are averaged over like B.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def preference_loss(r0: torch.Tensor, r1: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Bradley-Terry cross-entropy on summed rewards (eqs. 1-2).

    r0, r1: `[B, H]` per-step predicted rewards of the two segments. label: `[B]`, 1.0 when
    segment 1 is preferred, 0.0 when segment 0 is, 0.5 for "equal" (a soft target).
    P[sigma_1 > sigma_0] = exp(sum r1) / (exp(sum r0) + exp(sum r1)).
    """
    logits = torch.stack([r0.sum(-1), r1.sum(-1)], dim=-1)
    log_p = F.log_softmax(logits, dim=-1)
    target = torch.stack([1.0 - label, label], dim=-1).to(log_p.dtype)
    return -(target * log_p).sum(-1).mean()


def triplet_loss(
    anchor: torch.Tensor,
    positive: torch.Tensor,
    negative: torch.Tensor,
    margin: float,
    squared_negative: bool = False,
) -> torch.Tensor:
    """Triplet loss on per-step reward vectors (eq. 3), exactly as printed.

    mean_B max(0, ||a - p||^2 - ||a - n|| + margin): the anchor is an unlabeled segment, the
    positive the preferred and the negative the dis-preferred segment of a labelled pair.
    `squared_negative=True` gives the symmetric form with ||a - n||^2.
    """
    d_pos = (anchor - positive).pow(2).sum(-1)
    d_neg_sq = (anchor - negative).pow(2).sum(-1)
    # sqrt has an infinite derivative at 0; clamping keeps the gradient finite when a == n.
    d_neg = d_neg_sq if squared_negative else d_neg_sq.clamp_min(1e-12).sqrt()
    return F.relu(d_pos - d_neg + margin).mean()


def action_distance_loss(emb_i: torch.Tensor, emb_j: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    """Action-distance loss (eq. 4): mean of (||e_i - e_j||^2 - gap)^2.

    emb_i, emb_j: `[B, D]` penultimate-layer embeddings of states i < j of one recent
    trajectory; gap: `[B]` the regression target for their action distance, j - i (or a
    rescaled j - i, see RewardConfig.ad_gap_scale).
    """
    d_sq = (emb_i - emb_j).pow(2).sum(-1)
    return (d_sq - gap.to(d_sq.dtype)).pow(2).mean()


def preference_accuracy(r0: torch.Tensor, r1: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Fraction of strict labels (0 or 1) whose preferred segment has the larger summed reward.

    Ties in the prediction count for segment 0, as B-Pref's argmax does.
    """
    strict = label != 0.5
    predicted_second = r1.sum(-1) > r0.sum(-1)
    correct = (predicted_second == (label > 0.5)) & strict
    return correct.sum() / strict.sum().clamp_min(1)
