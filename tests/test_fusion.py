"""Fusion: similarity solver, registration (pairs and automatic), fusion, meshing, precision."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.clouds import PointCloud, read_ply
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.fusion import (FuseConfig, MeshConfig, PointPairs, RegisterConfig, RegistrationError, Similarity,
                            angles_to_rotation, fuse, mesh_cloud, precision_table, read_pairs, register,
                            solve_similarity)
from gsrecon.fusion.mesh import sample_mesh
from gsrecon.core.similarity import rotation_to_angles


def random_similarity(rng, scale_range=(0.8, 1.2), shift=1000.0) -> Similarity:
    a, b, g = rng.uniform(-math.pi, math.pi), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi)
    return Similarity(float(rng.uniform(*scale_range)), angles_to_rotation(a, b, g), rng.uniform(-shift, shift, 3))


# ---- the similarity solver -------------------------------------------------------------

def test_angles_round_trip_and_paper_matrix():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b, g = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        R = angles_to_rotation(a, b, g)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(angles_to_rotation(*rotation_to_angles(R)), R, atol=1e-12)
    # the printed matrix of eq. 3 (with the (2,1) element as the product gives it)
    a, b, g = 0.3, -0.2, 1.1
    ca, sa, cb, sb, cg, sg = math.cos(a), math.sin(a), math.cos(b), math.sin(b), math.cos(g), math.sin(g)
    paper = np.array([[cb * cg, cb * sg, -sb],
                      [-ca * sg + sa * sb * cg, ca * cg + sa * sb * sg, sa * cb],
                      [sa * sg + ca * sb * cg, -sa * cg + ca * sb * sg, ca * cb]])
    np.testing.assert_allclose(angles_to_rotation(a, b, g), paper, atol=1e-12)


def test_solver_recovers_exact_similarity():
    rng = np.random.default_rng(1)
    T = random_similarity(rng)
    src = rng.uniform(-20, 20, (6, 3))
    fit = solve_similarity(src, T.apply(src))
    assert fit.transform.scale == pytest.approx(T.scale, rel=1e-12)
    np.testing.assert_allclose(fit.transform.R, T.R, atol=1e-12)
    np.testing.assert_allclose(fit.transform.t, T.t, atol=1e-8)
    assert fit.rmse < 1e-9
    np.testing.assert_allclose(Similarity.from_matrix(fit.transform.matrix).matrix, T.matrix, atol=1e-8)


def test_solver_residuals_are_per_pair_errors():
    src = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    dst = src.copy()
    dst[3, 2] += 0.4  # one pair off by 0.4 m
    fit = solve_similarity(src, dst, with_scale=False)
    assert fit.residuals.argmax() == 3 and fit.residuals.max() > 0.2


@pytest.mark.parametrize("src, match", [
    (np.array([[0.0, 0, 0], [1, 0, 0]]), "at least 3 point pairs"),
    (np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]), "collinear"),
    (np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0]]), "same source point"),
    (np.array([[0.0, 0, 0], [1, 0, np.nan], [0, 1, 0]]), "NaN"),
])
def test_degenerate_pairs_rejected(src, match):
    with pytest.raises(InputDataError, match=match):
        solve_similarity(src, src + 1.0, names=[f"P{i}" for i in range(len(src))])


def test_pairs_csv(tmp_path):
    p = tmp_path / "pairs.csv"
    p.write_text("name,xs,ys,zs,xt,yt,zt\nA,0,0,0,1,1,1\nB,1,0,0,2,1,1\nC,0,1,0,1,2,1\n")
    pairs = read_pairs(p)
    assert pairs.names == ["A", "B", "C"] and pairs.source.shape == (3, 3)
    bad = tmp_path / "bad.csv"
    bad.write_text("name,xs,ys,zs,xt,yt\nA,0,0,0,1,1\n")
    with pytest.raises(InputDataError, match="bad.csv: missing column"):
        read_pairs(bad)
    bad.write_text("name,xs,ys,zs,xt,yt,zt\nA,0,zero,0,1,1,1\n")
    with pytest.raises(InputDataError, match="bad.csv:2: non-numeric"):
        read_pairs(bad)


# ---- registration on the synthetic town -------------------------------------------------

def building_clouds(tiny_town, rng, noise_m=0.01, uav_every=3):
    """TLS (target) and a UAV-like cloud (source: surface samples seen by the cameras, sparser and
    noisier) around one building of the tiny town, its roof corners, and the true surface there
    (samples of every surface, seen or not: what a model of the building should match)."""
    import json

    planes = json.loads((tiny_town / "gt/planes.json").read_text())["planes"]
    bid = planes[0]["building_id"]
    roof = np.array([v for p in planes if p["building_id"] == bid for v in p["polygon"]])
    centre = roof.mean(axis=0)
    tls = read_ply(tiny_town / "lidar/tls.ply").xyz
    surf = read_ply(tiny_town / "gt/surface.ply").xyz
    surf_all = read_ply(tiny_town / "gt/surface_all.ply").xyz
    near = lambda x: np.linalg.norm(x[:, :2] - centre[:2], axis=1) < 14.0
    tls = tls[near(tls)]
    uav = surf[near(surf)][::uav_every]
    uav = uav + rng.normal(0, noise_m, uav.shape)
    # four roof corners: the highest polygon vertices spread around the building
    corners = roof[np.argsort(-roof[:, 2])]
    picked = [corners[0]]
    for c in corners[1:]:
        if all(np.linalg.norm(c[:2] - p[:2]) > 4.0 for p in picked):
            picked.append(c)
        if len(picked) == 4:
            break
    return uav, tls, np.asarray(picked), surf_all[near(surf_all)]


def test_registration_with_noisy_pairs_meets_accuracy(tiny_town):
    rng = np.random.default_rng(7)
    uav, tls, corners, _ = building_clouds(tiny_town, rng)
    truth = random_similarity(rng)
    source = truth.apply(uav)
    # corners picked by hand: 0.5-1.7 m wrong in the target frame
    err = rng.normal(size=(len(corners), 3))
    err *= (rng.uniform(0.5, 1.7, len(corners)) / np.linalg.norm(err, axis=1))[:, None]
    pairs = PointPairs([f"R#{i}" for i in range(len(corners))], truth.apply(corners), corners + err)
    reg = register(source, tls, RegisterConfig(), pairs=pairs)
    est = reg.transform
    expect = truth.inverse()
    dR = est.R @ expect.R.T
    angle = math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    c = source.mean(axis=0)
    assert angle < 0.05, angle
    assert abs(est.scale - expect.scale) / expect.scale < 1e-3
    # translation error where the data is (the translation vector itself depends on the origin)
    assert np.linalg.norm(est.apply(c[None]) - expect.apply(c[None])) < 0.02
    assert reg.coarse.rmse > reg.fine.rmse
    assert len(reg.pair_residuals["error_m"]) == 4 and max(reg.pair_residuals["error_m"]) > 0.2


def automatic_trials(tiny_town, n):
    """Register n random similarities (scale 0.8-1.2) without pairs; count the successes."""
    rng = np.random.default_rng(11)
    uav, tls, _, _ = building_clouds(tiny_town, rng)
    cfg = RegisterConfig(scale_min=0.75, scale_max=1.35)  # covers 1/1.2 .. 1/0.8
    ok = 0
    for trial in range(n):
        truth = random_similarity(rng)
        source = truth.apply(uav)
        try:
            reg = register(source, tls, cfg, seed=trial)
        except RegistrationError:
            continue
        c = source.mean(axis=0)
        expect = truth.inverse()
        ok += np.linalg.norm(reg.transform.apply(c[None]) - expect.apply(c[None])) < 0.02 \
            and abs(reg.transform.scale / expect.scale - 1) < 1e-3
    return ok


def test_automatic_coarse_alignment_without_pairs(tiny_town):
    assert automatic_trials(tiny_town, 3) == 3


@pytest.mark.slow
def test_automatic_coarse_alignment_nine_of_ten(tiny_town):
    assert automatic_trials(tiny_town, 10) >= 9


def test_non_overlapping_clouds_fail_clearly():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 10, (2000, 3))
    b = rng.uniform(0, 10, (2000, 3)) + [500.0, 0, 0]
    pairs = PointPairs(["A", "B", "C"], np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]),
                       np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]))
    with pytest.raises(RegistrationError, match="do not overlap"):
        register(a, b, pairs=pairs)


def test_bad_clouds():
    with pytest.raises(InputDataError, match="source cloud has 0 points"):
        register(np.zeros((0, 3)), np.zeros((100, 3)))
    x = np.random.default_rng(0).random((100, 3))
    x[5, 1] = np.nan
    with pytest.raises(InputDataError, match="target cloud contains NaN"):
        register(np.random.default_rng(1).random((100, 3)), x)


# ---- fusion, meshing, precision ---------------------------------------------------------

def test_fused_cloud_is_more_complete_than_each_source(tiny_town):
    rng = np.random.default_rng(5)
    uav, tls, _, gt = building_clouds(tiny_town, rng)
    fused = fuse([PointCloud(tls), PointCloud(uav)], FuseConfig())
    src = fused.cloud.fields["source"]
    assert set(np.unique(src)) == {0, 1}
    comp = {name: cloud_metrics(x, gt, thresholds=(0.05,)).recall[0.05]
            for name, x in (("tls", tls), ("uav", uav), ("fused", fused.cloud.xyz))}
    assert comp["fused"] > comp["tls"] and comp["fused"] > comp["uav"], comp


def test_fused_mesh_is_closer_to_truth(tiny_town):
    rng = np.random.default_rng(6)
    uav, tls, _, gt = building_clouds(tiny_town, rng)
    fused = fuse([PointCloud(tls), PointCloud(uav)], FuseConfig(voxel_m=0.05)).cloud.xyz
    cfg = MeshConfig(poisson_depth=8)
    score = {}
    for name, x in (("tls", tls[::4]), ("uav", uav), ("fused", fused)):
        m = mesh_cloud(x, cfg)
        pts = sample_mesh(m, 0.2)
        # F-score at 0.2 m: the reference samples are 0.2 m apart
        score[name] = cloud_metrics(pts, gt, thresholds=(0.2,)).fscore[0.2]
    assert score["fused"] > score["tls"] and score["fused"] > score["uav"], score


def test_poisson_takes_one_point_per_half_octree_cell_and_meshes_as_well_as_from_every_point(tiny_town):
    """The mesher's sample: one point per cell of half the finest octree cell (every point within a cell
    diagonal of a kept one, none two in a cell); ``sample_m: 0`` keeps every point (the reference). The
    mesh of the sample scores within 0.02 of the reference's F(0.2 m) and 1 cm of its accuracy."""
    from gsrecon.core.cells import cell_keys
    from gsrecon.fusion.mesh import poisson_sample

    rng = np.random.default_rng(6)
    uav, tls, _, gt = building_clouds(tiny_town, rng)
    fused = fuse([PointCloud(tls), PointCloud(uav)], FuseConfig(voxel_m=0.02)).cloud.xyz
    cfg = MeshConfig(poisson_depth=8)
    size = float(np.ptp(fused, axis=0).max()) / 2 ** 8 / 2
    keep = poisson_sample(fused, cfg)
    assert 0 < len(keep) < len(fused)
    assert len(np.unique(cell_keys(fused[keep], size))) == len(keep)
    d, _ = cKDTree(fused[keep]).query(fused)
    assert d.max() <= size * np.sqrt(3) + 1e-9
    np.testing.assert_array_equal(poisson_sample(fused, MeshConfig(sample_m=0)), np.arange(len(fused)))
    scores = {}
    for name, c in (("sample", cfg), ("every point", MeshConfig(poisson_depth=8, sample_m=0))):
        m = cloud_metrics(sample_mesh(mesh_cloud(fused, c), 0.2), gt, thresholds=(0.2,))
        scores[name] = (m.fscore[0.2], m.accuracy_mean_m)
    assert scores["sample"][0] >= scores["every point"][0] - 0.02, scores
    assert scores["sample"][1] <= scores["every point"][1] + 0.01, scores


def test_precision_table_hand_case():
    pts = {"A": np.array([0.0, 0, 0]), "B": np.array([3.0, 4, 0]), "C": np.array([3.0, 4, 12])}
    t = precision_table(pts, [("A", "B", 5.01), ("B", "C", 11.98), ("C", "A", 13.0)])
    assert [r["number"] for r in t.rows] == ["AB", "BC", "CA"]
    np.testing.assert_allclose([r["delta_m"] for r in t.rows], [0.01, -0.02, 0.0], atol=1e-12)
    assert t.sigma_m == pytest.approx(math.sqrt((0.01**2 + 0.02**2) / 2))
    assert "| AB |" in t.to_markdown() and t.to_csv().splitlines()[1].startswith("AB,5.0100,5.0000,0.0100,")
    with pytest.raises(InputDataError, match="point 'D' is measured but not on the model"):
        precision_table(pts, [("A", "D", 1.0), ("A", "B", 5.0)])


def test_icp_out_of_iterations_keeps_a_creep_and_refuses_a_drift(caplog):
    """ICP that runs out of iterations is kept when its last step moved less than 1 % of the threshold
    (nearest neighbours trading places: a demo run failed on a 0.3 mm-a-step creep at 0.1 m), and refused
    when it was still moving."""
    import logging

    from gsrecon.fusion.register import icp

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 20, (4000, 2))
    target = np.column_stack([xy, 0.3 * np.sin(xy[:, 0]) + 0.2 * np.cos(0.7 * xy[:, 1])])
    source = target[rng.permutation(len(target))[:3000]] + rng.normal(0, 0.005, (3000, 3))
    never = RegisterConfig(icp_thresholds_m=(0.1,), icp_max_iterations=6, icp_tolerance_m=0.0, voxel_m=0.2)
    with caplog.at_level(logging.WARNING, logger="gsrecon.fusion.register"):
        T, m, _ = icp(source, target, Similarity.identity(), never)
    assert "kept, a creep" in caplog.text and m.rmse < 0.02
    far = Similarity(1.0, np.eye(3), np.array([0.05, 0.0, 0.0]))
    with pytest.raises(RegistrationError, match=r"did not converge in 1 iterations at threshold 0.1 m \(the last step moved"):
        icp(source, target, far, dataclasses.replace(never, icp_max_iterations=1))


def test_normals_on_demand_match_open3d_and_are_estimated_once(monkeypatch):
    """ICP's target normals are estimated only at the points it pairs with (the PCA of the 30 nearest within
    the radius, Open3D's hybrid search): the same lines as Open3D's normals of every point, each point's
    estimated once however often it is asked for."""
    import importlib

    reg = importlib.import_module("gsrecon.fusion.register")   # the package's ``register`` is the function

    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 10, (6000, 2))
    xyz = np.column_stack([xy, 0.4 * np.sin(xy[:, 0]) + rng.normal(0, 0.003, len(xy))])
    xyz = np.vstack([xyz, [[50.0, 50.0, 50.0], [50.05, 50.0, 50.0]]])   # two points alone: too few neighbours
    ref = reg.estimate_normals(xyz, 0.5)
    lazy = reg.NormalsOnDemand(xyz, cKDTree(xyz), 0.5)
    calls = []
    real = reg.pca_normals
    monkeypatch.setattr(reg, "pca_normals", lambda *a, **k: (calls.append(len(a[2])), real(*a, **k))[1])
    j = rng.integers(0, 6000, 3000)
    first = lazy[j]
    again = lazy[np.concatenate([j[:100], j[:100]])]
    assert calls == [len(np.unique(j))]                     # the second request found every normal known
    np.testing.assert_array_equal(again[:100], first[:100])
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", first, ref[j])), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(lazy[np.array([6000, 6001])]), [[0, 0, 1], [0, 0, 1]])
