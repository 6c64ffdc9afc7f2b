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
    per core, the same labels (numbered by their first point). In the plane, over :data:`GRID_MIN_POINTS`
    points, by :func:`_pieces_on_grid` (a building's boundary midpoints: thousands of points, each with
    hundreds of others within ``eps``); else by every pair within ``eps`` (:func:`pieces_by_pairs`, the
    reference)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim == 2 and points.shape[1] == 2 and len(points) >= GRID_MIN_POINTS and eps > 0:
        return _pieces_on_grid(points, float(eps))
    return pieces_by_pairs(points, eps)


GRID_MIN_POINTS = 200
_BATCH = 1_000_000


def pieces_by_pairs(points: np.ndarray, eps: float) -> np.ndarray:
    """:func:`pieces_within` from every pair of points within ``eps`` (a k-d tree's pairs)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    return linked_components(n, pairs[:, 0], pairs[:, 1])


def _cell_offsets(reach: int, test) -> np.ndarray:
    """The cell offsets (dx, dy) of one half-plane (dx > 0, or dx == 0 and dy > 0) with ``test(|dx|, |dy|)``."""
    r = np.arange(-reach, reach + 1)
    dx, dy = (a.ravel() for a in np.meshgrid(r, r, indexing="ij"))
    half = (dx > 0) | ((dx == 0) & (dy > 0))
    keep = half & test(np.abs(dx), np.abs(dy))
    return np.column_stack([dx[keep], dy[keep]])


# cells of eps / 4: two cells whose boxes lie wholly within eps of each other (their far corners) are linked
# whatever points they hold; two whose boxes come within eps (their near corners) may be
_SURE = _cell_offsets(5, lambda ax, ay: (ax + 1) ** 2 + (ay + 1) ** 2 <= 13)
_MAYBE = _cell_offsets(5, lambda ax, ay: ((np.maximum(ax - 1, 0) ** 2 + np.maximum(ay - 1, 0) ** 2 <= 16)
                                          & ((ax + 1) ** 2 + (ay + 1) ** 2 > 13)))


def _pieces_on_grid(xy: np.ndarray, eps: float) -> np.ndarray:
    """:func:`pieces_within` in the plane, exactly, without every pair: the points binned in cells of
    ``eps / 4``. Points of one cell are linked (its diagonal is 0.35 eps), and so are the points of two cells
    whose boxes lie within 0.9 eps of each other; the components of these links are joined where two cells
    of different components could hold points within ``eps`` and a point pair does."""
    n = len(xy)
    h = eps / 4
    ij = np.floor((xy - xy.min(axis=0)) / h).astype(np.int64)
    width = int(ij[:, 1].max()) + 16
    key = (ij[:, 0] + 8) * width + ij[:, 1] + 8
    order = np.argsort(key, kind="stable")
    cells, start, count = np.unique(key[order], return_index=True, return_counts=True)
    cell_of = np.empty(n, dtype=np.int64)
    cell_of[order] = np.repeat(np.arange(len(cells)), count)

    def cell_pairs(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a_all, b_all = [], []
        for dx, dy in offsets:
            other = cells + dx * width + dy
            at = np.minimum(np.searchsorted(cells, other), len(cells) - 1)
            hit = cells[at] == other
            a_all.append(np.flatnonzero(hit))
            b_all.append(at[hit])
        return np.concatenate(a_all), np.concatenate(b_all)

    comp = linked_components(len(cells), *cell_pairs(_SURE))
    a, b = cell_pairs(_MAYBE)
    cross = comp[a] != comp[b]
    a, b = a[cross], b[cross]
    if len(a):
        # every point pair of those cell pairs, in batches: is one within eps?
        sizes = count[a] * count[b]
        linked = np.zeros(len(a), dtype=bool)
        sorted_xy = xy[order]
        eps2 = eps * eps
        csum = np.cumsum(sizes)
        lo = 0
        while lo < len(a):            # batches of about _BATCH point pairs
            hi = max(lo + 1, int(np.searchsorted(csum, csum[lo] - sizes[lo] + _BATCH, side="right")))
            sel = np.arange(lo, hi)
            pair = np.repeat(sel, sizes[sel])
            e = np.arange(len(pair)) - np.repeat(csum[sel] - sizes[sel] - (csum[lo] - sizes[lo]), sizes[sel])
            i = start[a[pair]] + e // count[b[pair]]
            j = start[b[pair]] + e % count[b[pair]]
            d = sorted_xy[i] - sorted_xy[j]
            linked[np.unique(pair[d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= eps2])] = True
            lo = hi
        comp = linked_components(int(comp.max()) + 1, comp[a[linked]], comp[b[linked]])[comp]
    lab = comp[cell_of]
    # numbered by each piece's first point
    first = np.full(int(lab.max()) + 1, n, dtype=np.int64)
    np.minimum.at(first, lab, np.arange(n))
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[lab]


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
