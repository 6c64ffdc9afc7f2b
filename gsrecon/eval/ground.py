"""Ground-filter errors against reference classes (Sithole & Vosselman 2004)."""

from __future__ import annotations

import numpy as np

from gsrecon.core.errors import InputDataError


def filter_errors(pred_ground: np.ndarray, ref_ground: np.ndarray) -> dict:
    """Sithole & Vosselman (2004): type I (ground rejected), type II (object accepted), total, kappa."""
    p = np.asarray(pred_ground, dtype=bool)
    r = np.asarray(ref_ground, dtype=bool)
    if p.shape != r.shape:
        raise InputDataError(f"classification lengths differ: {p.shape} vs {r.shape}")
    a = float(np.sum(r & p))     # ground kept
    b = float(np.sum(r & ~p))    # type I
    c = float(np.sum(~r & p))    # type II
    d = float(np.sum(~r & ~p))
    n = a + b + c + d
    po = (a + d) / n
    pe = ((a + b) * (a + c) + (c + d) * (b + d)) / n ** 2
    return {"type1": b / (a + b) if a + b else 0.0, "type2": c / (c + d) if c + d else 0.0,
            "total": (b + c) / n, "kappa": (po - pe) / (1 - pe) if pe < 1 else 1.0, "points": int(n)}
