"""Points binned into square (2-D) or cubic (3-D) cells, and one point kept per cell: the one thinning
rule of the package (ground filter working subset, roof modelling, fusion, registration)."""

from __future__ import annotations

import numpy as np


def cell_keys(xyz: np.ndarray, size: float) -> np.ndarray:
    """One int64 key per point ([N, 2] or [N, 3]) for the cell of edge ``size`` that holds it; keys are
    dense in the bounding box of the points (row-major)."""
    k = np.floor(xyz / size).astype(np.int64)
    k -= k.min(axis=0)
    dims = k.max(axis=0) + 1
    key = k[:, 0]
    for d in range(1, k.shape[1]):
        key = key * dims[d] + k[:, d]
    return key


def one_per_cell(keys: np.ndarray, rng: np.random.Generator | None = None, n_keys: int | None = None,
                 max_blocks: int = 1 << 18) -> np.ndarray:
    """Sorted indices of one point per distinct key: the first in input order (``rng`` None), or one drawn at
    random (keys in ``[0, n_keys)``; linear time, no sort of N).

    At random, each key's winner is its last point in a shuffled order. Up to ``max_blocks`` points that order
    is a full random permutation; beyond, the points go in runs of ``ceil(N / max_blocks)`` consecutive
    indices, the runs in random order and the same random order inside every run. Any global order
    correlates with z by chance when the cloud comes sorted by z (by about 1/sqrt(number of runs)):
    262 k runs make that 0.2 %, and reading runs instead of single points halves the cost at 10 M."""
    if rng is None:
        _, first = np.unique(keys, return_index=True)
        return np.sort(first)
    n = len(keys)
    run = max(1, -(-n // max_blocks))
    nb = -(-n // run)
    if run == 1:
        order = rng.permutation(n)
    else:
        order = (rng.permutation(nb)[:, None] * run + rng.permutation(run)[None, :]).ravel()
        if nb * run != n:
            order = order[order < n]
    winner = np.full(int(n_keys if n_keys is not None else keys.max() + 1), -1, dtype=np.int64)
    winner[keys[order]] = order        # repeated keys: the last in the shuffled order wins
    chosen = np.zeros(n, dtype=bool)
    chosen[winner[winner >= 0]] = True
    return np.flatnonzero(chosen)
