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


def mask_metrics_on_grid(pred: np.ndarray, pred_grid, gt: np.ndarray, gt_grid, valid: np.ndarray | None = None) -> dict:
    """:func:`mask_metrics` of a mask on another raster grid (:class:`gsrecon.core.frames.RasterGrid`):
    ``pred`` is read at the centre of every ``gt`` pixel (nearest pixel). Only reference pixels that
    fall inside ``pred``'s grid (and, when given, where ``valid`` on ``pred``'s grid is true) are
    scored; ``scored_share`` says how much of the reference that is."""
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.shape[:2] != (pred_grid.height, pred_grid.width) or gt.shape[:2] != (gt_grid.height, gt_grid.width):
        raise InputDataError("mask and grid sizes differ: predicted "
                             f"{pred.shape[:2]} vs {(pred_grid.height, pred_grid.width)}, reference "
                             f"{gt.shape[:2]} vs {(gt_grid.height, gt_grid.width)}")
    x, y = gt_grid.centres()
    col, row, inside = pred_grid.world_to_index(x, y)
    if valid is not None:
        inside[inside] = np.asarray(valid, dtype=bool)[row[inside], col[inside]]
    if not inside.any():
        raise InputDataError("the predicted mask does not overlap the reference")
    m = mask_metrics(pred[row[inside], col[inside]], gt[inside])
    return {**m, "scored_share": float(inside.mean())}
