"""Segmentation losses: soft Dice (class imbalance), optionally mixed with binary cross-entropy."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """1 - (2 sum(p t) + eps) / (sum(p) + sum(t) + eps) over the whole batch.

    Perfect prediction -> 0; both empty -> 0 (the eps terms); disjoint -> close to 1.
    """
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    return 1.0 - (2.0 * inter + eps) / (p.sum() + target.sum() + eps)


def dice_bce_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float = 1.0,
                  bce_weight: float = 0.5) -> torch.Tensor:
    loss = dice_weight * soft_dice_loss(logits, target)
    if bce_weight:
        loss = loss + bce_weight * F.binary_cross_entropy_with_logits(logits, target)
    return loss
