"""Our small-set clustering against scikit-learn's DBSCAN and scipy's connected components (the references)."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from sklearn.cluster import DBSCAN

from gsrecon.core import cluster
from gsrecon.core.cluster import dbscan, linked_components, pieces_by_pairs, pieces_within


def test_linked_components_are_scipys_connected_components():
    rng = np.random.default_rng(5)
    chain = np.arange(199)
    cases = [(1, [], []), (5, [], []), (200, chain[::-1] + 1, chain[::-1])]       # no edge; a path, hooked backwards
    cases += [(n, *rng.integers(0, n, size=(2, m))) for n, m in [(50, 20), (300, 280), (1000, 3000)]]
    for n, a, b in cases:
        graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
        ref = connected_components(graph, directed=False)[1]
        np.testing.assert_array_equal(linked_components(n, np.asarray(a), np.asarray(b)), ref)


def test_boundary_pieces_are_dbscans_single_linkage_clusters():
    rng = np.random.default_rng(3)
    for n, eps in [(1, 0.5), (7, 0.5), (300, 0.6), (800, 1.2)]:
        pts = rng.uniform(0, 20, size=(n, 2))
        np.testing.assert_array_equal(pieces_within(pts, eps), DBSCAN(eps=eps, min_samples=1).fit_predict(pts))
    assert pieces_within(np.zeros((0, 2)), 1.0).shape == (0,)


def test_boundary_pieces_on_the_grid_are_those_of_every_pair(monkeypatch):
    """The grid fast path against every pair within eps: scattered points, strips cut by gaps about eps wide,
    a lattice whose points lie exactly eps apart, and the point pairs checked in many small batches."""
    rng = np.random.default_rng(8)
    cases = []
    for k in range(60):
        n, eps = int(rng.integers(200, 2500)), float(rng.uniform(0.2, 2.0))
        if k % 3 == 0:
            pts = rng.uniform(0, rng.uniform(2, 60), size=(n, 2))
        elif k % 3 == 1:
            t = rng.uniform(0, 30, n)
            t = t[(t % 6) > eps * rng.uniform(0.9, 1.1)]
            pts = np.column_stack([t, rng.normal(0, 0.2, len(t))])
        else:
            pts = np.round(rng.uniform(0, 10, size=(n, 2)) / (eps / 2)) * (eps / 2)
        cases.append((pts, eps))
    for batch in (cluster._BATCH, 37):
        monkeypatch.setattr(cluster, "_BATCH", batch)
        pieces = []
        for pts, eps in cases:
            got = cluster._pieces_on_grid(pts, eps)
            np.testing.assert_array_equal(got, pieces_by_pairs(pts, eps))
            pieces.append(got.max() + 1)
    assert max(pieces) > 5 and min(pieces) == 1          # the cases hold one piece and many
    pts, eps = cases[0]
    monkeypatch.setattr(cluster, "_pieces_on_grid", lambda *a: pytest.fail("the grid path on a small set"))
    pieces_within(pts[:cluster.GRID_MIN_POINTS - 1], eps)


def test_dbscan_is_scikit_learns():
    """Core points, clusters in order, border points between two clusters, noise: label for label."""
    rng = np.random.default_rng(11)
    for n, eps, k in [(1, 1.0, 1), (1, 1.0, 3), (40, 1.0, 3), (400, 0.8, 4), (1500, 0.5, 6), (1500, 1.5, 20)]:
        blobs = rng.normal(size=(n, 2)) * 0.6 + rng.integers(0, 6, size=(n, 1)) * 2.2    # touching blobs
        pts = np.vstack([blobs, rng.uniform(-3, 15, size=(n // 4, 2))])                  # and noise
        ref = DBSCAN(eps=eps, min_samples=k).fit_predict(pts)
        got = dbscan(pts, eps, k)
        assert (ref >= 0).any() or n == 1
        np.testing.assert_array_equal(got, ref)
    assert dbscan(np.zeros((0, 2)), 1.0, 3).shape == (0,)
