"""Summary statistics shared by the stages' reports and the evaluation."""

from __future__ import annotations

import numpy as np


def distance_stats(d: np.ndarray) -> dict:
    """mean, RMSE and 95th percentile of distances."""
    d = np.asarray(d, dtype=np.float64)
    return {"mean_m": float(d.mean()), "rmse_m": float(np.sqrt((d**2).mean())),
            "p95_m": float(np.percentile(d, 95)), "n": int(len(d))}
