"""Consistent normal orientation (gsrecon.fusion.orient) on a scene whose outward normals are known: a
gable-roofed house on open ground, sampled with noise, its normals estimated from the points (so they bend
round the edges, as real ones do) and their signs scrambled. Open3D's orient_normals_consistent_tangent_plane
is the reference."""

import numpy as np
import pytest

from gsrecon.fusion.orient import orient_normals


def house(rng, spacing=0.15):
    """Points and outward unit normals of ground (20 x 20 m) and a 8 x 6 m house: 4 m walls, a 30 deg gable roof."""
    pts, nrm = [], []

    def patch(origin, u, v, nu, nv, normal):
        a, b = np.meshgrid(np.arange(nu) * spacing, np.arange(nv) * spacing, indexing="ij")
        p = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
        pts.append(p + rng.normal(0, 0.01, p.shape))
        nrm.append(np.tile(normal, (len(p), 1)))

    x0, y0, w, d, h = 6.0, 7.0, 8.0, 6.0, 4.0
    g = np.mgrid[0:20:spacing, 0:20:spacing].reshape(2, -1).T
    g = g[~((g[:, 0] > x0) & (g[:, 0] < x0 + w) & (g[:, 1] > y0) & (g[:, 1] < y0 + d))]
    pts.append(np.column_stack([g, rng.normal(0, 0.01, len(g))]))
    nrm.append(np.tile([0.0, 0, 1], (len(g), 1)))
    ex, ey, ez = np.eye(3)
    n_w, n_d, n_h = int(w / spacing), int(d / spacing), int(h / spacing)
    patch(np.array([x0, y0, 0]), ex, ez, n_w, n_h, -ey)                   # south wall
    patch(np.array([x0, y0 + d, 0]), ex, ez, n_w, n_h, ey)                # north wall
    patch(np.array([x0, y0, 0]), ey, ez, n_d, n_h, -ex)                   # west wall
    patch(np.array([x0 + w, y0, 0]), ey, ez, n_d, n_h, ex)                # east wall
    t = np.tan(np.radians(30))
    slope = np.array([0.0, 1.0, t]) / np.hypot(1, t)
    n_roof = int(np.hypot(d / 2, d / 2 * t) / spacing)
    patch(np.array([x0, y0, h]), ex, slope, n_w, n_roof, np.array([0.0, -t, 1]) / np.hypot(1, t))
    back = slope * [1, -1, 1]
    patch(np.array([x0, y0 + d, h]), ex, back, n_w, n_roof, np.array([0.0, t, 1]) / np.hypot(1, t))
    return np.concatenate(pts), np.concatenate(nrm)


@pytest.fixture(scope="module")
def scene():
    import open3d as o3d

    rng = np.random.default_rng(0)
    xyz, truth = house(rng)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.4, max_nn=30))
    scrambled = np.asarray(pcd.normals) * rng.choice([-1.0, 1.0], len(xyz))[:, None]
    return xyz, truth, scrambled


def agreement(a, b):
    """Share of the normals on b's side, where b's side is clear (estimates within 60 deg of it up to sign)."""
    dot = np.einsum("ij,ij->i", a, b)
    clear = np.abs(dot) > 0.5
    return float((dot[clear] > 0).mean())


def test_orientation_recovers_the_outward_normals_as_the_reference_does(scene):
    import open3d as o3d

    xyz, truth, scrambled = scene
    ours = orient_normals(xyz, scrambled, k=15)
    np.testing.assert_allclose(np.abs(ours), np.abs(scrambled))       # only signs change
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.normals = o3d.utility.Vector3dVector(scrambled.copy())
    pcd.orient_normals_consistent_tangent_plane(15)
    ref = np.asarray(pcd.normals)
    ref = -ref if (ref[:, 2] < 0).mean() > 0.5 else ref
    assert agreement(ours, truth) >= 0.99, agreement(ours, truth)
    assert agreement(ours, truth) >= agreement(ref, truth) - 0.005, (agreement(ours, truth), agreement(ref, truth))


def test_each_separate_piece_faces_up_and_results_repeat(scene):
    xyz, truth, scrambled = scene
    far = xyz + [100.0, 0, 0]                                         # a second town, unconnected
    both = orient_normals(np.concatenate([xyz, far]), np.concatenate([scrambled, -scrambled]))
    assert agreement(both[:len(xyz)], truth) >= 0.99 and agreement(both[len(xyz):], truth) >= 0.99
    np.testing.assert_array_equal(orient_normals(xyz, scrambled), orient_normals(xyz, scrambled))


def test_tiny_inputs():
    one = np.array([[0.0, 0, -1]])
    np.testing.assert_array_equal(orient_normals(np.zeros((1, 3)), one), one)
    two = orient_normals(np.array([[0.0, 0, 0], [0.1, 0, 0]]), np.array([[0.0, 0, 1], [0, 0, -1]]))
    np.testing.assert_array_equal(two, [[0, 0, 1], [0, 0, 1]])
    dup = orient_normals(np.zeros((5, 3)), np.tile([0.0, 0, -1], (5, 1)))   # five copies of one point
    np.testing.assert_array_equal(dup, np.tile([0.0, 0, 1], (5, 1)))
