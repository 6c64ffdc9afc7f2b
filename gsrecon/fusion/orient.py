"""Consistent orientation of point normals (Hoppe et al. 1992, "Surface reconstruction from unorganized
points", section 3.3): a minimum spanning tree of the k-nearest-neighbour graph, each edge weighted
1 - |n_i . n_j| so that the tree follows smooth surfaces first, and every normal flipped to agree with its
parent's along the tree. Each connected piece of the graph is oriented on its own and then turned so that
most of its normals face up (+z: roofs and ground of an aerial scene; walls take the side their roofs' and
ground's neighbours give them).

This is what Open3D's ``orient_normals_consistent_tangent_plane`` does (its graph adds the Euclidean
minimum spanning tree to the kNN edges); Open3D's runs in one thread and took 82 s on the demo's 1.4 M
meshed points. Here the neighbour search is scipy's cKDTree in ``GSRECON_NUM_THREADS`` threads, the tree
scipy's Kruskal, and the flips along the tree are products of edge signs to each piece's root, found by
pointer jumping (log2 of the tree's depth vectorised steps, not one step per point)."""

from __future__ import annotations

import numpy as np

from gsrecon.core.runtime import num_threads


def orient_normals(xyz: np.ndarray, normals: np.ndarray, k: int = 15) -> np.ndarray:
    """``normals`` [N, 3] (unit, any sign) of points ``xyz`` [N, 3], flipped to a consistent orientation."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    n = len(xyz)
    if n < 2:
        return nrm.copy()
    k = min(k, n - 1)
    _, nb = cKDTree(xyz).query(xyz, k=k + 1, workers=num_threads())
    i = np.repeat(np.arange(n), k)
    j = nb[:, 1:].ravel()
    ok = (j < n) & (j != i)                     # duplicates of a point may come first; keep the others
    i, j = i[ok], j[ok]
    # scipy's sparse graphs drop zero weights: parallel normals get a tiny positive weight instead
    w = 1.0 - np.abs(np.einsum("ij,ij->i", nrm[i], nrm[j])) + 1e-9
    tree = minimum_spanning_tree(coo_matrix((w, (i, j)), shape=(n, n)).tocsr())
    tree = (tree + tree.T).tocsr()
    n_pieces, piece = connected_components(tree, directed=False)
    # one traversal of every piece: a virtual root joined to the first point of each piece
    first = np.unique(piece, return_index=True)[1]
    t = tree.tocoo()
    rows = np.concatenate([t.row, np.full(n_pieces, n), first])
    cols = np.concatenate([t.col, first, np.full(n_pieces, n)])
    joined = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    _, parent = breadth_first_order(joined, n, directed=False, return_predecessors=True)
    parent = parent[:n]
    root = parent == n                          # the first point of each piece keeps its sign
    parent = np.where(root, np.arange(n), parent)
    # sign of each point relative to its parent, then products along the path to the root
    sign = np.where(np.einsum("ij,ij->i", nrm, nrm[parent]) < 0, -1.0, 1.0)
    sign[root] = 1.0
    up = parent
    while not np.array_equal(up, up[up]):
        sign = sign * sign[up]
        up = up[up]
    out = nrm * sign[:, None]
    # each piece turned so that most of its normals face up
    down = np.bincount(piece, weights=(out[:, 2] < 0).astype(float), minlength=n_pieces)
    size = np.bincount(piece, minlength=n_pieces)
    flip = down > 0.5 * size
    out[flip[piece]] *= -1.0
    return out
