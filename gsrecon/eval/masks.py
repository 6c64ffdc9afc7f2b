"""Binary mask metrics: Dice (F1), IoU, accuracy, precision, recall."""

from __future__ import annotations

import numpy as np

from gsrecon.core.errors import InputDataError


def mask_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    pred = np.asarray(pred) > 0
    gt = np.asarray(gt) > 0
    if pred.shape != gt.shape:
        raise InputDataError(f"mask shapes differ: predicted {pred.shape}, reference {gt.shape}")
    tp = float((pred & gt).sum())
    fp = float((pred & ~gt).sum())
    fn = float((~pred & gt).sum())
    tn = float((~pred & ~gt).sum())
    dice = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0
    iou = tp / (tp + fp + fn) if tp + fp + fn else 1.0
    return {"dice": dice, "iou": iou, "accuracy": (tp + tn) / pred.size,
            "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0,
            "positive_share_pred": (tp + fp) / pred.size, "positive_share_gt": (tp + fn) / pred.size}
