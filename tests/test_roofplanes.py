"""Roof-plane extraction (sequential RANSAC + normal consistency + DBSCAN patches) on hand-made roofs."""

import math

import numpy as np
import pytest

from gsrecon.core.errors import InputDataError
from gsrecon.geom.roofplanes import RoofPlaneConfig, extract_roof_planes, fit_plane, grow_roof_planes, ransac_plane


def _roof(kind: str, rng, noise=0.03, density=8.0):
    """Points on a 12 x 8 m roof (eave 6 m): 'gable' (ridge along x, 30 deg), 'hip' (4 faces, 30 deg),
    'flat'; plus sparse wall points."""
    n = int(12 * 8 * density)
    xy = rng.uniform([0, 0], [12, 8], (n, 2))
    t = math.tan(math.radians(30))
    if kind == "flat":
        z = np.full(n, 6.0)
    elif kind == "gable":
        z = 6.0 + t * (4 - np.abs(xy[:, 1] - 4))
    else:
        z = 6.0 + t * np.minimum(4 - np.abs(xy[:, 1] - 4), 6 - np.abs(xy[:, 0] - 6))
    walls = np.column_stack([rng.uniform(0, 12, 80), np.zeros(80), rng.uniform(0, 6, 80)])
    return np.vstack([np.column_stack([xy, z + rng.normal(0, noise, n)]), walls])


@pytest.mark.parametrize("extract", [extract_roof_planes, grow_roof_planes])
@pytest.mark.parametrize("kind, count", [("flat", 1), ("gable", 2), ("hip", 4)])
def test_planes_of_simple_roofs(kind, count, extract):
    pts = _roof(kind, np.random.default_rng(1))
    planes = extract(pts)
    assert len(planes) == count
    for p in planes:
        assert abs(np.linalg.norm(p.normal) - 1) < 1e-9 and p.normal[2] > 0
        assert p.slope_deg == pytest.approx(0 if kind == "flat" else 30, abs=2.0)
        assert p.rmse_m < 0.06
        # every inlier lies on the plane
        assert np.abs(pts[p.index] @ p.normal + p.d).max() < 0.2
    # walls are never roof planes
    taken = np.concatenate([p.index for p in planes])
    assert (taken >= len(pts) - 80).sum() <= 4


@pytest.mark.parametrize("ring_at_once", [1, 32, 10**9])
def test_region_growth_fast_path_takes_the_reference_points_in_order(monkeypatch, ring_at_once):
    """Ring by ring (Python floats, or arrays from ``ring_at_once`` points) against point by point in numpy:
    the same planes from the same points in the same order, on noisy hip and gable roofs with a crown."""
    from gsrecon.geom import roofplanes as RP

    rng = np.random.default_rng(4)
    crown = rng.normal([6, 4, 9], [1.5, 1.5, 1.0], (150, 3))
    clouds = [_roof("hip", rng, noise=0.05, density=20.0), np.vstack([_roof("gable", rng, noise=0.08), crown])]
    fast = RP._Growth.grow
    for pts in clouds:
        monkeypatch.setattr(RP._Growth, "grow", lambda self, seed, label: fast(self, seed, label, ring_at_once))
        got = grow_roof_planes(pts)
        monkeypatch.setattr(RP._Growth, "grow", RP._Growth.grow_reference)
        ref = grow_roof_planes(pts)
        assert len(got) == len(ref) >= 2
        for a, b in zip(got, ref):
            np.testing.assert_array_equal(a.index, b.index)
            np.testing.assert_array_equal(a.normal, b.normal)
            assert a.d == b.d


def test_growing_and_ransac_agree_on_a_hip_roof():
    pts = _roof("hip", np.random.default_rng(5), noise=0.05)
    a = sorted(extract_roof_planes(pts), key=lambda p: tuple(np.round(p.normal, 1)))
    b = sorted(grow_roof_planes(pts), key=lambda p: tuple(np.round(p.normal, 1)))
    assert len(a) == len(b) == 4
    for p, q in zip(a, b):
        assert math.degrees(math.acos(min(1.0, float(p.normal @ q.normal)))) < 2.0
        assert abs(p.d - q.d) < 0.2
        overlap = len(np.intersect1d(p.index, q.index)) / len(np.union1d(p.index, q.index))
        assert overlap > 0.8


def test_deterministic():
    pts = _roof("hip", np.random.default_rng(2))
    a = extract_roof_planes(pts)
    b = extract_roof_planes(pts)
    assert [len(p.index) for p in a] == [len(p.index) for p in b]


def test_fit_plane_exact():
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 10, (50, 2))
    pts = np.column_stack([xy, 2 + 0.5 * xy[:, 0]])
    n, d, rmse = fit_plane(pts)
    assert rmse < 1e-9 and n[2] > 0
    np.testing.assert_allclose(n, np.array([-0.5, 0, 1]) / math.sqrt(1.25), atol=1e-9)


def test_bad_input():
    with pytest.raises(InputDataError):
        extract_roof_planes(np.zeros((2, 3)))
    with pytest.raises(InputDataError):
        grow_roof_planes(np.full((10, 3), np.nan))
    with pytest.raises(InputDataError):
        RoofPlaneConfig(max_slope_deg=95)


def test_ransac_plane_finds_the_plane_among_outliers_and_repeats_itself():
    rng = np.random.default_rng(7)
    xy = rng.uniform(0, 10, (600, 2))
    plane = np.column_stack([xy, 0.3 * xy[:, 0] + 2.0 + rng.normal(0, 0.02, 600)])
    clutter = rng.uniform((0, 0, 0), (10, 10, 8), (400, 3))
    xyz = np.vstack([plane, clutter])
    results = [ransac_plane(xyz, 0.1, 300, np.random.default_rng(0)) for _ in range(3)]
    n, d, inl = results[0]
    assert abs(n @ np.array([-0.3, 0, 1]) / np.linalg.norm([-0.3, 0, 1])) > 0.999
    assert (inl < 600).mean() > 0.95 and len(inl) > 0.95 * 600
    assert all(np.array_equal(r[2], inl) and np.allclose(r[0], n) for r in results[1:])


def test_the_fewest_points_of_a_plane_follow_the_spacing():
    from gsrecon.geom.roofplanes import MIN_POINTS_FLOOR, plane_min_points

    cfg = RoofPlaneConfig(min_plane_m2=1.25)
    assert plane_min_points(cfg, 0.2) == cfg.min_points                # dense: the cap
    assert plane_min_points(cfg, 0.35) == math.ceil(1.25 / 0.35 ** 2)  # 11: the points of 1.25 m²
    assert plane_min_points(cfg, 1.0) == MIN_POINTS_FLOOR              # sparse: the floor
    assert plane_min_points(RoofPlaneConfig(), 1.0) == cfg.min_points  # off by default
    assert plane_min_points(RoofPlaneConfig(min_points=5, min_plane_m2=1.25), 1.0) == 5   # a lower one kept
    with pytest.raises(InputDataError, match="min_plane_m2"):
        RoofPlaneConfig(min_plane_m2=-1)


def test_a_small_face_of_a_sparse_roof_is_a_plane():
    """A 1.6 m x 1.2 m face (a dormer's) on a gable roof at 6 points/m²: 11-12 points, fewer than the 15
    a dense roof needs, but those of more than 1.25 m² of roof at this spacing: with ``min_plane_m2: 1.25``
    it is a plane, with the default not."""
    rng = np.random.default_rng(4)
    pts = _roof("gable", rng, density=6.0)
    xy = rng.uniform([3.0, 1.0], [4.6, 2.2], (12, 2))
    face = np.column_stack([xy, 9.0 + 0.8 * (xy[:, 0] - 3.0) + rng.normal(0, 0.02, 12)])   # 39 deg, 2 m up
    pts = np.vstack([pts, face])
    on_face = lambda planes: [p for p in planes if (p.index >= len(pts) - 12).sum() >= 10]   # noqa: E731
    assert len(on_face(grow_roof_planes(pts, RoofPlaneConfig(min_plane_m2=1.25)))) == 1
    assert on_face(grow_roof_planes(pts)) == []


def test_the_fewest_points_follow_the_spacing_only_where_the_crowns_are_out():
    """roofplanes.min_plane_m2 auto (None): the points of 1.25 m² with a tree mask or the cloud's classes,
    the fixed count without them (unmasked crowns would make small planes too); a number given is kept."""
    from gsrecon.geom.buildings import BuildingsConfig, resolve_min_plane
    from gsrecon.geom.roofplanes import MASKED_MIN_PLANE_M2, plane_min_points

    auto = BuildingsConfig()
    assert auto.roofplanes.min_plane_m2 is None and plane_min_points(auto.roofplanes, 0.35) == 15
    assert resolve_min_plane(auto, crowns_out=True).roofplanes.min_plane_m2 == MASKED_MIN_PLANE_M2 == 1.25
    assert plane_min_points(resolve_min_plane(auto, crowns_out=True).roofplanes, 0.35) == 11
    assert resolve_min_plane(auto, crowns_out=False).roofplanes.min_plane_m2 == 0.0
    given = BuildingsConfig(roofplanes=RoofPlaneConfig(min_plane_m2=2.0))
    assert resolve_min_plane(given, crowns_out=False).roofplanes.min_plane_m2 == 2.0


def test_normal_choices_are_checked():
    with pytest.raises(InputDataError, match="normal_choices"):
        RoofPlaneConfig(normal_choices=0)
    with pytest.raises(InputDataError, match="choice_neighbors"):
        RoofPlaneConfig(choice_neighbors=2)


def _edge_roof(kind: str, rng, noise: float):
    """Points (8 per m²) on a 12 x 8 m 'gable' (30 deg faces, ridge at y = 4) or 'step' (two flat parts
    1.5 m apart at y = 4), each point's true normal and its distance to the edge."""
    n = 12 * 8 * 8
    xy = rng.uniform([0, 0], [12, 8], (n, 2))
    y = xy[:, 1]
    if kind == "gable":
        s, c = math.sin(math.radians(30)), math.cos(math.radians(30))
        z = math.tan(math.radians(30)) * (4 - np.abs(y - 4))
        true = np.where((y < 4)[:, None], [0.0, -s, c], [0.0, s, c])
    else:
        z = np.where(y < 4, 0.0, 1.5)
        true = np.tile([0.0, 0.0, 1.0], (n, 1))
    return np.column_stack([xy, z + rng.normal(0, noise, n)]), true, np.abs(y - 4)


@pytest.mark.parametrize("kind", ["gable", "step"])
def test_chosen_normals_stay_on_their_face_beside_a_ridge_or_a_step(kind):
    """Under 10 cm of noise (the degraded lidar's), a point within 1 m of a ridge or a step whose own 12
    neighbours straddle both sides takes the flattest of its 12 nearest points' 20-point neighbourhoods:
    more than 90 % of them end within 10 deg of their face's normal (own normals: under 75 %), and the
    faces' normals scatter less (a median under 4.5 deg against over 5.5)."""
    from gsrecon.geom.roofplanes import knn_normals

    near_own, near_chosen, med_own, med_chosen = [], [], [], []
    for seed in range(3):
        pts, true, edge = _edge_roof(kind, np.random.default_rng(seed), 0.10)
        for normals, near, med in [(knn_normals(pts, 12).normals, near_own, med_own),
                                   (knn_normals(pts, 20, 12, 0.25).normals, near_chosen, med_chosen)]:
            err = np.degrees(np.arccos(np.clip(np.abs(np.sum(normals * true, axis=1)), 0, 1)))
            near.append(np.mean(err[edge < 1.0] < 10))
            med.append(np.median(err))
    assert np.mean(near_chosen) > 0.9 and np.mean(near_own) < 0.75
    assert np.mean(med_chosen) < 4.5 and np.mean(med_own) > 5.5


def test_chosen_normals_are_those_of_the_point_by_point_reference():
    from gsrecon.geom.roofplanes import knn_normals, knn_normals_reference

    rng = np.random.default_rng(3)
    pts = np.vstack([_roof("hip", rng, noise=0.08), rng.normal([6, 4, 9], [1.5, 1.5, 1.0], (100, 3))])
    for choices, distance in [(12, 0.25), (6, 0.05)]:
        got, ref = knn_normals(pts, 20, choices, distance).normals, knn_normals_reference(pts, 20, choices, distance)
        # the same neighbourhood's normal (up to the sign of a wall's, whose z is 0 to rounding)
        np.testing.assert_allclose(np.abs(np.sum(got * ref, axis=1)), 1.0, atol=1e-12)
    assert not np.allclose(knn_normals(pts, 20, 12, 0.25).normals, knn_normals(pts, 20).normals)


@pytest.mark.parametrize("spacing, sigma", [(0.35, 0.03), (0.35, 0.10), (0.1, 0.02), (0.2, 0.1)])
def test_range_noise_reads_the_noise_of_a_roof(spacing, sigma):
    """The noise across the surface, one sigma, from the points alone, noise as large as the spacing
    included: within 6 % on a flat roof; on a 30-degree gable with its walls, where neighbourhoods across
    the ridge and the walls (a quarter of the points of this small roof at 0.35 m) lift the lower quantile,
    from 5 % under to 20 % over, never the low side that would make the tolerance too tight."""
    from gsrecon.geom.roofplanes import range_noise

    rng = np.random.default_rng(3)
    flat = _roof("flat", rng, noise=sigma, density=1 / spacing ** 2)[:-80]     # the walls left out
    assert range_noise(flat) == pytest.approx(sigma, rel=0.06)
    gable = _roof("gable", rng, noise=sigma, density=1 / spacing ** 2)
    assert 0.95 < range_noise(gable) / (sigma * math.cos(math.radians(30))) < 1.20
    assert range_noise(gable[:5]) == 0.0


def test_the_plane_tolerance_follows_the_clouds_noise():
    """roofplanes.distance_m is a floor: where the crowns are out first (a tree mask, the cloud's classes),
    a cloud of 10 cm noise gets 2.5 sigma and one of 3 cm keeps the floor; where the point rule tells the
    crowns, the floor stays (the noise is still measured); noise_factor 0 keeps distance_m whatever the
    noise; a noise given is taken as it is; a negative factor or noise is refused."""
    from gsrecon.geom.buildings import BuildingsConfig, resolve_plane_distance

    rng = np.random.default_rng(4)
    quiet, noisy = _roof("gable", rng, noise=0.03), _roof("gable", rng, noise=0.10)
    cfg, noise = resolve_plane_distance(BuildingsConfig(), quiet, crowns_out=True)
    assert cfg.roofplanes.distance_m == 0.15 and noise < 0.05
    cfg, noise = resolve_plane_distance(BuildingsConfig(), noisy, crowns_out=True)
    assert cfg.roofplanes.distance_m == pytest.approx(2.5 * noise) and 0.2 < cfg.roofplanes.distance_m < 0.25
    cfg, same = resolve_plane_distance(BuildingsConfig(), noisy, crowns_out=False)
    assert cfg.roofplanes.distance_m == 0.15 and same == noise
    off = BuildingsConfig(roofplanes=RoofPlaneConfig(noise_factor=0))
    assert resolve_plane_distance(off, noisy, crowns_out=True)[0].roofplanes.distance_m == 0.15
    given = BuildingsConfig(roofplanes=RoofPlaneConfig(noise_m=0.1))          # a noise the user knows
    cfg, noise = resolve_plane_distance(given, quiet, crowns_out=True)
    assert noise == cfg.roofplanes.noise_m == 0.1 and cfg.roofplanes.distance_m == pytest.approx(0.25)
    with pytest.raises(InputDataError):
        RoofPlaneConfig(noise_factor=-1)
    with pytest.raises(InputDataError):
        RoofPlaneConfig(noise_m=-0.1)
