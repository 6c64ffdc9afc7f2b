"""Clusters of the few hundred to few thousand points of one building: connected components of a graph,
single linkage within a radius, and DBSCAN, each giving scikit-learn's (or scipy's) labels exactly, at a
fraction of their per-call cost on such small sets (a k-d tree's pairs and vectorised union-find, no
estimator objects or sparse-graph validation). The whole cloud's clustering, where that cost is nothing
beside the work, stays with scikit-learn (``gsrecon.geom.candidates``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def linked_components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Component label of each of ``n`` nodes linked by the edges (a[k], b[k]), numbered in the order of
    each component's first node (scipy's ``connected_components`` labels): every root takes the smallest
    root it is linked to, then every node jumps to its root, until no edge links two roots."""
    lab = np.arange(n)
    a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    while len(a):
        ra, rb = lab[a], lab[b]
        split = ra != rb
        if not split.any():
            break
        ra, rb = ra[split], rb[split]
        low = np.minimum(ra, rb)
        np.minimum.at(lab, ra, low)                 # roots point to themselves: hook each onto the lower
        np.minimum.at(lab, rb, low)
        while True:                                 # pointer jumping to the roots
            up = lab[lab]
            if np.array_equal(up, lab):
                break
            lab = up
    return np.unique(lab, return_inverse=True)[1].astype(np.int64)


def pieces_within(points: np.ndarray, eps: float) -> np.ndarray:
    """Labels of the connected pieces of ``points`` [N, D] linked within ``eps``: DBSCAN with one sample
    per core, the same labels (numbered by their first point)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    return linked_components(n, pairs[:, 0], pairs[:, 1])


def dbscan(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """scikit-learn's ``DBSCAN(eps, min_samples).fit_predict(points)``: a point with at least
    ``min_samples`` points within ``eps`` (itself included) is a core point; core points linked within
    ``eps`` make a cluster, numbered in the order of their first core point; a point that is not core takes
    the lowest-numbered cluster with a core point within ``eps`` of it (scikit-learn expands one cluster
    whole, then the next), or -1 (noise)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    core = 1 + np.bincount(a, minlength=n) + np.bincount(b, minlength=n) >= min_samples
    both = core[a] & core[b]
    comp = linked_components(n, a[both], b[both])
    labels = np.full(n, -1, dtype=np.int64)
    if not core.any():
        return labels
    labels[core] = np.unique(comp[core], return_inverse=True)[1]      # components of core points, in order
    # border points: the lowest cluster among their core neighbours
    ends = np.concatenate([np.column_stack([a, b]), np.column_stack([b, a])])   # (border, core) candidates
    ends = ends[~core[ends[:, 0]] & core[ends[:, 1]]]
    if len(ends):
        best = np.full(n, np.iinfo(np.int64).max)
        np.minimum.at(best, ends[:, 0], labels[ends[:, 1]])
        border = best < np.iinfo(np.int64).max
        labels[border] = best[border]
    return labels
