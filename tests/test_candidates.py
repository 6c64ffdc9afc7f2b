"""Building candidates: HISA noise, VDVI, tree-mask projection, height filter, DBSCAN footprints."""

import numpy as np
import pytest
import shapely

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.geom.candidates import (CandidateConfig, NoiseConfig, cluster_candidates, height_above,
                                     hisa_outliers, on_mask, statistical_outliers, vdvi)


def test_hisa_cuts_sparse_tails_only():
    rng = np.random.default_rng(0)
    body = np.concatenate([rng.uniform(0.5, 2.5, 20000), rng.uniform(9, 11, 8000)])   # ground, roofs
    birds = np.array([80.0, 81.0, 95.0])
    pits = np.array([-40.0, -38.0])
    z = np.concatenate([body, birds, pits])
    out = hisa_outliers(z, bin_m=3.0, min_fraction=0.0005)
    assert not out[:len(body)].any()
    assert out[len(body):].all()


def test_hisa_keeps_sparse_middle():
    z = np.concatenate([np.zeros(10000), np.full(3, 12.0), np.full(10000, 24.0)])
    assert not hisa_outliers(z, 3.0, 0.001).any()


def test_statistical_outliers_finds_isolated_point():
    rng = np.random.default_rng(1)
    xyz = np.vstack([rng.uniform(0, 10, (2000, 3)) * [1, 1, 0.01], [[5, 5, 8.0]]])
    out = statistical_outliers(xyz, 16, 3.0)
    assert out[-1] and out[:-1].mean() < 0.01


def test_vdvi_hand_values():
    rgb = np.array([[0, 255, 0], [100, 100, 100], [0, 0, 0], [50, 60, 200], [200, 40, 40]])
    v = vdvi(rgb)
    assert v["green"][0] == pytest.approx(1.0) and v["green"][1] == pytest.approx(0.0) and v["green"][2] == 0
    assert v["blue"][3] == pytest.approx((400 - 110) / (400 + 110))
    assert v["red"][4] == pytest.approx((400 - 80) / (400 + 80))
    with pytest.raises(InputDataError):
        vdvi(np.zeros((3, 4)))


def test_on_mask_uses_raster_convention():
    grid = RasterGrid(x0=100.0, y0=50.0, gsd_m=0.5, width=4, height=2)
    mask = np.zeros((2, 4), np.uint8)
    mask[0, 3] = 255                   # top-right pixel: x in [101.5, 102), y in [49.5, 50)
    xy = np.array([[101.7, 49.8], [101.7, 49.2], [100.1, 49.8], [120.0, 49.8]])
    assert on_mask(xy, mask, grid).tolist() == [True, False, False, False]
    with pytest.raises(InputDataError, match="does not match"):
        on_mask(xy, np.zeros((3, 4)), grid)


def _two_boxes(rng):
    g = rng.uniform(0, 60, (12000, 2))
    z = np.zeros(len(g))
    b1 = (g[:, 0] > 5) & (g[:, 0] < 20) & (g[:, 1] > 5) & (g[:, 1] < 15)
    b2 = (g[:, 0] > 35) & (g[:, 0] < 55) & (g[:, 1] > 30) & (g[:, 1] < 50)
    z[b1], z[b2] = 6.0, 9.0
    shed = np.column_stack([rng.uniform(40, 41, 8), rng.uniform(5, 6, 8), np.full(8, 3.0)])   # a tiny object
    return np.vstack([np.column_stack([g, z]), shed])


def test_cluster_candidates_boxes_and_status_records():
    xyz = _two_boxes(np.random.default_rng(2))
    cands = cluster_candidates(xyz, xyz[:, 2], CandidateConfig(min_points=20))
    assert len(cands) == 3
    ok = [c for c in cands if c.ok]
    assert len(ok) == 2
    assert [c.status for c in cands if not c.ok][0].startswith("too few points")
    truth = [shapely.box(5, 5, 20, 15), shapely.box(35, 30, 55, 50)]
    for c, t in zip(sorted(ok, key=lambda c: c.footprint.centroid.x), truth):
        assert c.footprint.intersection(t).area / c.footprint.union(t).area > 0.85
    assert sorted(round(c.height_m) for c in ok) == [6, 9]
    assert [c.id for c in cands] == ["c0001", "c0002", "c0003"]


def _step(rng, gap, *, alley=False, upper=9.0):
    """A building of two levels, a roof at ``upper`` over x 5-15 and one at 6 m beyond it, ``gap`` metres
    east: the lower roof's strip in the wall's shadow (no point), or with ``alley`` the ground between two
    buildings (ground points there). Ground at 0 around them; 12 points/m²."""
    g = rng.uniform(0, 40, (int(40 * 40 * 12), 2))
    z = np.zeros(len(g))
    up = (g[:, 0] > 5) & (g[:, 0] < 15) & (g[:, 1] > 10) & (g[:, 1] < 20)
    low = (g[:, 0] > 15 + gap) & (g[:, 0] < 27) & (g[:, 1] > 10) & (g[:, 1] < 20)
    hidden = (g[:, 0] >= 15) & (g[:, 0] <= 15 + gap) & (g[:, 1] > 10) & (g[:, 1] < 20)
    z[up], z[low] = upper, 6.0
    keep = ~hidden if not alley else np.ones(len(g), bool)
    return np.column_stack([g, z])[keep]


@pytest.mark.parametrize("gap, alley, upper, clusters", [
    (1.1, False, 9.0, 1),      # the 3 m wall's shadow: one building
    (1.1, True, 9.0, 2),       # the same gap holding ground points: an alley between two buildings
    (3.0, False, 9.0, 2),      # wider than the radius + 3 m x tan 30°: two
    (1.1, False, 6.0, 2),      # no wall: no shadow to explain the gap
])
def test_a_wall_s_shadow_joins_a_building_s_two_levels(gap, alley, upper, clusters):
    xyz = _step(np.random.default_rng(4), gap, alley=alley, upper=upper)
    cfg = CandidateConfig(eps_m=0.75)
    ok = [c for c in cluster_candidates(xyz, xyz[:, 2], cfg) if c.ok]
    assert len(ok) == clusters
    if clusters == 1:
        assert ok[0].footprint.intersection(shapely.box(5, 10, 27, 20)).area > 0.9 * 22 * 10
    off = [c for c in cluster_candidates(xyz, xyz[:, 2], CandidateConfig(eps_m=0.75, shadow_deg=0)) if c.ok]
    assert len(off) == 2                  # DBSCAN alone splits them every time


def test_wall_points_beside_a_building_are_not_joined_to_it():
    """A shadow lies between two roofs: a strip of 40 wall points 1.2 m out from the roof's edge (under the
    eave, the ground at its foot hidden too) stays a cluster of its own, too small to be a building."""
    rng = np.random.default_rng(5)
    xyz = _step(rng, 40.0)                                           # the upper roof alone, ground around
    xyz = xyz[~((xyz[:, 0] >= 15) & (xyz[:, 0] <= 16.4) & (xyz[:, 1] > 10) & (xyz[:, 1] < 20))]
    wall = np.column_stack([rng.uniform(16.2, 16.3, 40), np.linspace(11, 19, 40), rng.uniform(3, 5.5, 40)])
    cands = cluster_candidates(np.vstack([xyz, wall]), np.r_[xyz[:, 2], wall[:, 2]], CandidateConfig(eps_m=0.75))
    assert min(len(c.index) for c in cands) == 40 and len(cands) == 2


def test_cluster_candidates_bad_input():
    with pytest.raises(InputDataError, match="heights"):
        cluster_candidates(np.zeros((10, 3)), np.zeros(9))
    with pytest.raises(InputDataError, match="eps_m"):
        CandidateConfig(eps_m=0)
    with pytest.raises(InputDataError, match="shadow_deg"):
        CandidateConfig(shadow_deg=90)
    with pytest.raises(InputDataError, match="bin_m"):
        NoiseConfig(bin_m=-1)
    assert cluster_candidates(np.zeros((10, 3)), np.zeros(10)) == []


def test_candidates_on_synthetic_town(tmp_path):
    """Ground filter -> tree mask of the true orthophoto -> height filter -> DBSCAN, against the
    town's footprints. (IoU before any footprint regularisation: hulls of the points lie half a
    spacing inside the walls, and the tree mask cuts overhung roofs.)"""
    from gsrecon.core.io.atomic import read_json
    from gsrecon.core.io.rasters import read_image
    from gsrecon.geom.ground import ground_filter
    from gsrecon.synth import preset
    from gsrecon.synth.generate import synthesize_als, synthesize_ortho
    from gsrecon.synth.scene import build_scene

    cfg = preset("tiny", seed=5)
    als = synthesize_als(cfg)
    synthesize_ortho(cfg, tmp_path)
    mask = read_image(tmp_path / "ortho" / "trees.png", grayscale=True)
    grid = RasterGrid.from_json(read_json(tmp_path / "ortho" / "ortho.json"))
    g = ground_filter(als.xyz)
    h = height_above(als.xyz, g.dtm, g.grid)
    drop = g.ground | hisa_outliers(als.xyz[:, 2]) | on_mask(als.xyz[:, :2], mask, grid)
    h[drop] = -1.0
    cands = cluster_candidates(als.xyz, h)
    scene = build_scene(cfg)
    gts = [shapely.union_all([shapely.Polygon(p.corners) for p in b.spec.parts]) for b in scene.buildings]
    assert len([c for c in cands if c.ok]) == len(gts)
    for gp in gts:
        best = max((c for c in cands if c.ok), key=lambda c: c.footprint.intersection(gp).area)
        assert best.footprint.intersection(gp).area / best.footprint.union(gp).area > 0.88


def test_hull_keeps_a_courtyard_open():
    """A U of three wings around a 3.5 m wide yard: the hull by edge length (4 point spacings) follows
    the yard instead of bridging it."""
    rng = np.random.default_rng(3)
    U = shapely.union_all([shapely.box(0, 0, 16, 6), shapely.box(0, 0, 6.25, 16), shapely.box(9.75, 0, 16, 16)])
    xy = rng.uniform(0, 16, (int(12 * 256), 2))
    xy = xy[shapely.contains_xy(U, xy[:, 0], xy[:, 1])]
    xyz = np.column_stack([xy, np.full(len(xy), 8.0)])
    [c] = cluster_candidates(xyz, xyz[:, 2], CandidateConfig())
    assert c.ok
    assert c.footprint.intersection(U).area / c.footprint.union(U).area > 0.93
    yard = shapely.box(6.75, 7.0, 9.25, 15.5)
    assert c.footprint.intersection(yard).area < 0.05 * yard.area
    with pytest.raises(InputDataError, match="hull_edge_spacings"):
        CandidateConfig(hull_edge_spacings=-1)
