"""Segmentation losses: soft Dice (class imbalance), optionally mixed with binary cross-entropy; a
``weight`` (1 labelled, 0 nodata) leaves unlabelled pixels out of both."""

from __future__ import annotations

import torch
from torch.nn import functional as F


def soft_dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0,
                   weight: torch.Tensor | None = None) -> torch.Tensor:
    """1 - (2 sum(w p t) + eps) / (sum(w p) + sum(w t) + eps) over the whole batch.

    Perfect prediction -> 0; both empty -> 0 (the eps terms); disjoint -> close to 1.
    """
    p = torch.sigmoid(logits)
    if weight is not None:
        p, target = p * weight, target * weight
    inter = (p * target).sum()
    return 1.0 - (2.0 * inter + eps) / (p.sum() + target.sum() + eps)


def dice_bce_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float = 1.0,
                  bce_weight: float = 0.5, weight: torch.Tensor | None = None) -> torch.Tensor:
    loss = dice_weight * soft_dice_loss(logits, target, weight=weight)
    if bce_weight:
        if weight is None:
            bce = F.binary_cross_entropy_with_logits(logits, target)
        else:
            bce = (F.binary_cross_entropy_with_logits(logits, target, reduction="none") * weight).sum() \
                / weight.sum().clamp_min(1.0)
        loss = loss + bce_weight * bce
    return loss
