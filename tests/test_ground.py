"""Ground filter on synthetic airborne lidar (flat town, steep terraced town), raster helpers, CLI."""

import json

import numpy as np
import pytest

from gsrecon.core.cells import one_per_cell
from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.eval.ground import filter_errors, surface_ground_errors
from gsrecon.geom import raster as R
from gsrecon.geom.ground import GROUND, LOW_NOISE as LOW_NOISE_CLASS, OTHER, GroundConfig, ground_filter
from gsrecon.geom.ground.cloth_pool import TiledCloth, cloth_tiles, csf_tiled
from gsrecon.geom.ground.csf import csf_cloth, csf_ground, one_cloth_thread, openmp_runtimes
from gsrecon.geom.ground.lownoise import low_outliers
from gsrecon.geom.ground.retest import classify_points, retest, retest_bounds, retest_dtm, retest_round
from gsrecon.geom.ground.walls import wall_feet, wall_feet_reference
from gsrecon.synth import preset
from gsrecon.synth.generate import synthesize_als
from gsrecon.synth.sensors import GROUND as ASPRS_GROUND, LOW_NOISE
from tolerances import tol

STEEP = dict(terrain_slope=(0.25, 0.1), terrain_relief_m=3.0, terrain_terrace_m=4.0,
             terrain_terrace_width_m=25.0, als_noise_fraction=0.003)


@pytest.fixture(scope="module")
def flat_als():
    return synthesize_als(preset("tiny", seed=3))


@pytest.fixture(scope="module")
def steep_als():
    return synthesize_als(preset("tiny", seed=3, **STEEP))


@pytest.fixture(scope="module")
def flat_ground(flat_als):
    """The default filter's result on the flat town (computed once; tests only read it)."""
    return ground_filter(flat_als.xyz)


@pytest.fixture(scope="module")
def steep_ground(steep_als):
    """The default filter's result on the steep town (computed once; tests only read it)."""
    return ground_filter(steep_als.xyz)


def _truth(als):
    return als.fields["classification"] == ASPRS_GROUND


def test_flat_town_errors(flat_als, flat_ground):
    res = flat_ground
    e = filter_errors(res.ground, _truth(flat_als))
    assert e["total"] < 0.005 and e["type1"] < 0.005 and e["type2"] < 0.01, e
    assert e["kappa"] > 0.98


def test_a_cloud_without_classes_is_scored_by_the_nearest_truth_surface():
    """Each point takes its nearest truth sample's class within the distance; farther points are left out."""
    from gsrecon.synth.scene import CROWN, ROOF, SHRUB, TERRAIN

    g = np.mgrid[0:20:0.25, 0:20:0.25].reshape(2, -1).T
    terrain = np.column_stack([g, np.zeros(len(g))])
    roof = np.column_stack([g[(g < 5).all(1)] + 8, np.full(int((g < 5).all(1).sum()), 6.0)])
    crown = np.column_stack([g[(g < 3).all(1)] + 1, np.full(int((g < 3).all(1).sum()), 4.0)])
    bush = np.column_stack([g[(g < 1.5).all(1)] + [16, 2], np.full(int((g < 1.5).all(1).sum()), 1.0)])
    surf = np.concatenate([terrain, roof, crown, bush])
    sem = np.concatenate([np.full(len(terrain), TERRAIN), np.full(len(roof), ROOF), np.full(len(crown), CROWN),
                          np.full(len(bush), SHRUB)])
    rng = np.random.default_rng(0)
    cloud = surf + rng.normal(0, 0.03, surf.shape)
    far = np.array([[5.0, 5.0, 2.5], [15.0, 15.0, 9.0]])                 # floaters: left out
    xyz = np.concatenate([cloud, far])
    pred = np.concatenate([sem == TERRAIN, [True, False]])
    e = surface_ground_errors(xyz, pred, surf, sem)
    assert e["kappa"] == pytest.approx(1.0) and e["total"] == 0 and e["building_as_ground"] == 0
    assert e["points"] == len(cloud) and e["labelled"] == pytest.approx(len(cloud) / len(xyz))
    assert e["building_points"] == len(roof) and e["shrub_points"] == len(bush) and e["shrub_as_ground"] == 0
    # a tenth of the roof and half the bush taken as ground: type II and the two shares say so
    wrong = pred.copy()
    hit = np.flatnonzero(sem == ROOF)[::10]
    wrong[hit] = True
    wrong[np.flatnonzero(sem == SHRUB)[::2]] = True
    e = surface_ground_errors(xyz, wrong, surf, sem)
    assert e["building_as_ground"] == pytest.approx(len(hit) / len(roof))
    assert e["roof_as_ground"] == len(hit) and e["wall_as_ground"] == 0
    assert e["shrub_as_ground"] == pytest.approx(np.ceil(len(bush) / 2) / len(bush))
    assert e["type2"] == pytest.approx((len(hit) + np.ceil(len(bush) / 2)) / (len(roof) + len(crown) + len(bush)))
    assert e["kappa"] < 1
    with pytest.raises(InputDataError, match="ground flags"):
        surface_ground_errors(xyz, pred[:-1], surf, sem)
    with pytest.raises(InputDataError, match="within 0.5 m"):
        surface_ground_errors(xyz + 100.0, pred, surf, sem)


def test_steep_terraces_beat_plain_csf(steep_als, steep_ground):
    """Risers of 4 m over 5 m on a 27 % slope: the package defaults lose a large share of the ground."""
    truth = _truth(steep_als)
    ours = filter_errors(steep_ground.ground, truth)
    plain = filter_errors(csf_ground(steep_als.xyz), truth)
    assert plain["type1"] > 0.2, plain             # the case the extra passes are for
    assert ours["total"] < 0.03 and ours["type2"] < 0.01, ours
    assert ours["total"] < plain["total"] / 5


def test_low_noise_never_ground(steep_als, steep_ground):
    cls = steep_als.fields["classification"]
    res = steep_ground
    low = cls == LOW_NOISE
    assert low.sum() >= 20
    # every below-ground return is reported as low noise or at least not taken as ground
    assert (res.ground & low).sum() <= 0.15 * low.sum()
    assert (res.low_noise & low).sum() >= 0.7 * low.sum()
    assert (res.low_noise & res.ground).sum() == 0


def test_dtm_follows_terrain(steep_ground):
    from gsrecon.synth.scene import build_scene

    res = steep_ground
    scene = build_scene(preset("tiny", seed=3, **STEEP))
    x, y = res.grid.centres()
    ok = np.isfinite(res.dtm)
    xy = np.column_stack([x[ok], y[ok]])
    xmin, ymin, xmax, ymax = scene.bounds
    inner = (xy[:, 0] > xmin + 5) & (xy[:, 0] < xmax - 5) & (xy[:, 1] > ymin + 5) & (xy[:, 1] < ymax - 5)
    err = res.dtm[ok][inner] - scene.terrain.z(xy[inner])
    assert inner.sum() > 1000
    assert np.median(np.abs(err)) < 0.1
    assert np.percentile(np.abs(err), 95) < 0.6   # under buildings: interpolated


def test_deterministic_and_input_order(flat_als, flat_ground):
    a = flat_ground
    b = ground_filter(flat_als.xyz)              # a second run
    assert np.array_equal(a.ground, b.ground)
    perm = np.random.default_rng(0).permutation(len(flat_als))
    c = ground_filter(flat_als.xyz[perm])
    # the classification belongs to the points, not to their order (CSF is order independent up to ties)
    assert (c.ground != a.ground[perm]).mean() < 0.002


def test_parameter_rule_follows_the_data(flat_als, flat_ground, steep_ground):
    f = flat_ground.params
    s = steep_ground.params
    assert f.rigidness > s.rigidness == 1
    assert s.slope_p90 > 0.15 and f.slope_p90 < s.slope_p90
    # spacing of an 8 pt/m2 scan: about 0.35 m; cloth resolution at least 1 m
    assert 0.25 < f.spacing_m < 0.5 and f.cloth_resolution_m == pytest.approx(1.0)
    # sparse points (one per 9 m2): a coarser cloth on a gentle slope, 1 m on a steep one
    rng = np.random.default_rng(2)
    xy = rng.uniform(0, 300, (10000, 2))
    gentle = ground_filter(np.column_stack([xy, 0.02 * xy[:, 0]])).params
    assert 2.5 < gentle.spacing_m < 3.5 and gentle.rigidness == 3
    assert gentle.cloth_resolution_m == pytest.approx(0.5 * gentle.spacing_m)
    steep = ground_filter(np.column_stack([xy, 0.4 * xy[:, 0]])).params
    assert steep.rigidness == 1 and steep.cloth_resolution_m == 1.0
    # a fixed value overrides the rule
    assert ground_filter(flat_als.xyz, GroundConfig(rigidness=2, cloth_resolution_m=1.5)).params.rigidness == 2


def test_tiled_cloth_matches_whole_cloth():
    """The tiled cloth (fast path for large areas) against one cloth over everything (reference)."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 420, (70000, 2))
    z = 0.08 * xy[:, 0] + 3 * np.sin(xy[:, 1] / 60) + rng.normal(0, 0.05, len(xy))
    roof = ((xy[:, 0] % 40) < 12) & ((xy[:, 1] % 40) < 12)
    xyz = np.column_stack([xy, z + np.where(roof, 8.0, 0.0)])
    kw = dict(resolution=1.0, rigidness=2, slope_smooth=True, detrend=True)
    whole = csf_ground(xyz, **kw)
    tiled = csf_tiled(xyz, tile_m=150.0, margin_m=10.0, **kw)
    assert (whole == ~roof).mean() > 0.995
    assert (tiled == whole).mean() > 0.995
    assert (tiled == ~roof).mean() > 0.995


def test_cloth_classification_is_the_packages(steep_als):
    """Our classification against the exported cloth (fast path) gives the package's own masks
    (``do_filtering``, the reference), slope post-processing included; both run the cloth on one
    OpenMP thread (:func:`one_cloth_thread`), so the two cloths are the same."""
    xyz = steep_als.xyz
    for kw in (dict(resolution=1.0, rigidness=1, slope_smooth=True), dict(resolution=0.7, rigidness=3),
               dict(resolution=1.0, rigidness=1, slope_smooth=True, detrend=True)):
        ours = csf_ground(xyz, **kw)
        package = csf_ground(xyz, package_classification=True, **kw)
        assert (ours != package).sum() == 0 and 0.1 < ours.mean() < 0.95, kw
    cloth = csf_cloth(xyz, resolution=1.0)
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    assert cloth.x0 < lo[0] and cloth.y0 < lo[1] and cloth.step == 1.0
    assert cloth.x0 + (cloth.heights.shape[1] - 1) > hi[0] and cloth.y0 + (cloth.heights.shape[0] - 1) > hi[1]


def test_cloth_does_not_depend_on_the_thread_count(steep_als, monkeypatch):
    """The package's cloth on several OpenMP threads differs with their count (its parallel constraint
    loop races); pinned to one, the cloth and the filter's classes are the same for any
    ``GSRECON_NUM_THREADS``, tiles run on several worker processes give the one-worker result, and tiles
    run in this process give it too, whatever torch's thread count (torch's libgomp, loaded globally, is
    the runtime the package's loops bind to here: pinning only the package's own copy left 44-60 points
    of this cloud that changed from run to run with torch on 3 threads)."""
    import torch

    libs = openmp_runtimes()
    assert len(libs) >= 2, "the CSF package's OpenMP runtime (and torch's) were not found"
    xyz = steep_als.xyz
    kw = dict(resolution=1.0, rigidness=1, slope_smooth=True, detrend=True)
    tiles = cloth_tiles(xyz[:, :2], 25.0, 10.0)
    assert tiles is not None and len(tiles) >= 4
    one = csf_tiled(xyz, tiles=tiles, workers=1, **kw)           # one worker process, a tile at a time
    assert np.array_equal(csf_tiled(xyz, tiles=tiles, workers=3, **kw), one)
    before = [lib.omp_get_max_threads() for lib in libs]
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(3)                 # as a torch user on a 3-core machine would leave it
    try:
        with one_cloth_thread():
            assert [lib.omp_get_max_threads() for lib in libs] == [1] * len(libs)
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 3
        for lib in libs:
            lib.omp_set_num_threads(3)
        a = csf_cloth(xyz, resolution=1.0, rigidness=1, slope_smooth=True).heights
        for _ in range(2):                   # the race showed in a different set of points each run
            assert np.array_equal(csf_tiled(xyz, tiles=tiles, **kw), one)
    finally:
        torch.set_num_threads(torch_threads)
        for lib, n in zip(libs, before):
            lib.omp_set_num_threads(n)
    b = csf_cloth(xyz, resolution=1.0, rigidness=1, slope_smooth=True).heights
    assert np.array_equal(a, b)
    cfg = GroundConfig(tile_m=25.0)
    classes = {}
    for n in ("1", "2"):
        monkeypatch.setenv("GSRECON_NUM_THREADS", n)
        classes[n] = ground_filter(xyz, cfg).ground
    assert np.array_equal(classes["1"], classes["2"])


def test_started_cloth_gives_the_same_mask_whatever_runs_meanwhile(steep_als):
    """:class:`TiledCloth` sends the first tiles and returns; the filter sorts its grids while the
    workers run the cloth. The mask must be the in-process one (the reference) for one tile or several,
    one worker or two, with numpy work in between. A cloth abandoned for another, and a worker that
    dies mid-tile, are errors, not a stale mask or a hang."""
    import gsrecon.geom.ground.cloth_pool as G

    xyz = steep_als.xyz
    kw = dict(resolution=1.0, rigidness=1, slope_smooth=True, detrend=True)
    tiles = cloth_tiles(xyz[:, :2], 25.0, 10.0)
    ref_tiled = csf_tiled(xyz, tiles=tiles, **kw)
    ref_whole = csf_ground(xyz, **kw)
    for workers in (1, 2):
        several = TiledCloth(xyz, tiles=tiles, workers=workers, **kw)
        np.sort(np.random.default_rng(0).random(2_000_000))          # the caller's own work
        assert np.array_equal(several.result(), ref_tiled)
        assert several.result() is several.result()                    # collected once
        one = TiledCloth(xyz, workers=workers, **kw)                  # fits in one 250 m tile
        assert np.array_equal(one.result(), ref_whole)
    abandoned = TiledCloth(xyz, tiles=tiles, workers=2, **kw)
    second = TiledCloth(xyz, workers=2, **kw)        # would otherwise read the first one's masks
    assert np.array_equal(second.result(), ref_whole)
    with pytest.raises(RuntimeError, match="abandoned"):
        abandoned.result()
    pool = G._ClothWorkers.get(1)
    run = TiledCloth(xyz, workers=1, **kw)
    pool.procs[0].kill()
    with pytest.raises(RuntimeError, match=r"cloth worker \d+ exited"):
        run.result()
    assert np.array_equal(TiledCloth(xyz, workers=1, **kw).result(), ref_whole)   # a fresh worker takes over


def test_chunked_classification_matches_the_reference_round():
    rng = np.random.default_rng(5)
    g = RasterGrid(x0=-3.0, y0=40.0, gsd_m=0.5, width=70, height=90)
    yy, xx = np.mgrid[0:90, 0:70]
    dtm = 0.3 * xx + 2 * np.sin(yy / 7) + rng.normal(0, 0.05, xx.shape)
    xy = np.column_stack([rng.uniform(-5, 34, 20000), rng.uniform(-7, 42, 20000)])
    sample = R.Bilinear(g, xy)
    z = sample(dtm) + rng.normal(0, 1.0, len(xy))
    cand = rng.random(len(xy)) < 0.9
    kw = dict(t0=0.3, k_above=0.5, k_below=2.0)
    ref_g, ref_b = retest_round(z, dtm, sample, cand, **kw)
    ours_g, ours_b = classify_points(np.column_stack([xy, z]), retest_bounds(dtm, g.gsd_m, **kw), g, cand, chunk=777)
    assert 0.2 < ref_g.mean() < 0.8 and ref_b.sum() > 100
    assert (ours_g != ref_g).sum() <= 2 and (ours_b != ref_b).sum() <= 2     # ties at the bound only


def test_incremental_retest_matches_classifying_every_point_each_round(steep_als):
    """The re-test classifies again only the points whose four DTM pixels moved their bounds; a plain
    loop that classifies every working point each round must end at the same ground, round for round."""
    xyz = steep_als.xyz
    grid = R.grid_for(xyz, 0.5)
    cells = R.SortedCells(grid, xyz[:, :2], xyz[:, 2])
    seed = np.abs(xyz[:, 2] - csf_cloth(xyz, resolution=1.0, rigidness=1).height_at(xyz)) < 0.5
    kw = dict(t0=0.3, k_above=0.5, k_below=2.0)
    plain, rounds = seed.copy(), []
    for _ in range(6):
        plain = classify_points(xyz, retest_bounds(retest_dtm(cells, plain), 0.5, **kw), grid)[0]
        rounds.append(plain)
    assert (rounds[0] != seed).sum() > 100 and (rounds[-1] != rounds[0]).sum() > 10     # rounds do move points
    for k in (1, 2, 6):
        ours, _ = retest(xyz, seed, cells=cells, iterations=k, **kw)
        assert np.array_equal(ours, rounds[k - 1]), k


def _terraces(n: int, density: float, seed: int = 0):
    """Regular terraces (4 m risers over 5 m every 25 m on a 10 % slope) with 12 m box buildings 8 m
    tall on a 40 m lattice, random point order: (xyz, ground truth)."""
    rng = np.random.default_rng(seed)
    side = float(np.sqrt(n / density))
    xy = rng.uniform(0, side, (n, 2))
    z = 0.1 * xy[:, 0] + 3 * np.sin(xy[:, 1] / 60) + rng.normal(0, 0.05, n)
    z += 4.0 * (np.floor(xy[:, 0] / 25.0) + np.clip((xy[:, 0] % 25.0 - 20.0) / 5.0, 0, 1))
    roof = ((xy[:, 0] % 40) < 12) & ((xy[:, 1] % 40) < 12)
    return np.column_stack([xy, z + np.where(roof, 8.0, 0.0)]), ~roof


def test_windowed_late_rounds_match_whole_raster_rounds(monkeypatch):
    """From the third round on, the re-test may re-make its DTM on the tiles around what changed only.
    The fill of a window sees only the window, so the result may differ from whole-raster rounds; on
    terraces where the filter settles it does not. (On the tiny steep town the levelling passes never
    settle — each moves 0.5-2 % of the points — and its error swings between 0.04 % and 1.7 % with any
    perturbation: the thread count, or the window size. It is no place to compare two fast paths.)"""
    import gsrecon.geom.ground.retest as G

    calls = []
    real = G._windowed_dtm
    monkeypatch.setattr(G, "_windowed_dtm", lambda *a: calls.append(1) or real(*a))
    xyz, truth = _terraces(300_000, 10.0)
    whole = ground_filter(xyz, GroundConfig(retest_window_px=0))
    assert not calls
    for px in (16, 64):
        windowed = ground_filter(xyz, GroundConfig(retest_window_px=px))
        assert calls, f"no round was windowed with {px}-pixel tiles"
        calls.clear()
        assert (windowed.ground != whole.ground).sum() <= 10, px
    assert filter_errors(whole.ground, truth)["total"] < 1e-3


def test_one_per_cell_is_one_fair_draw_per_cell():
    rng = np.random.default_rng(6)
    g = RasterGrid(x0=0.0, y0=100.0, gsd_m=1.0, width=100, height=100)
    xy = rng.uniform(0, 100, (40000, 2))
    z = rng.normal(size=len(xy))
    order = np.argsort(z)                   # a cloud that comes sorted by z: the draw must not care
    xy, z = xy[order], z[order]
    key = R.cell_index(g, xy)
    counts = np.bincount(key, minlength=g.width * g.height)
    first = np.r_[0, np.cumsum(counts)][:-1]
    by_cell = np.argsort(key, kind="stable")            # within a cell, in z order
    rank = np.empty(len(xy), dtype=np.int64)
    rank[by_cell] = np.arange(len(xy)) - first[key[by_cell]]
    for max_blocks in (1 << 18, 8000):                  # a full permutation; runs of 5 points
        pick = one_per_cell(R.cell_index(g, xy), rng, g.height * g.width, max_blocks=max_blocks)
        assert np.array_equal(np.sort(key[pick]), np.unique(key)) and np.all(np.diff(pick) > 0)
        # the chosen point's rank in z among its cell's points is uniform: mean (count - 1) / 2
        several = counts[key[pick]] >= 2
        rel = rank[pick][several] / (counts[key[pick]][several] - 1)
        assert abs(rel.mean() - 0.5) < 0.03, (max_blocks, rel.mean())


def test_sorted_cells_medians_are_the_per_cell_medians():
    rng = np.random.default_rng(7)
    g = RasterGrid(x0=0.0, y0=10.0, gsd_m=1.0, width=10, height=10)
    xy = rng.uniform(0, 10, (3000, 2))
    z = rng.normal(100, 5, len(xy)).round(1)            # many ties
    mask = rng.random(len(xy)) < 0.7
    med = R.SortedCells(g, xy, z).median(mask)
    key = R.cell_index(g, xy)
    for k in range(100):
        vals = np.sort(z[mask & (key == k)])
        expect = vals[(len(vals) - 1) // 2] if len(vals) else np.nan
        assert med.ravel()[k] == expect or (np.isnan(expect) and np.isnan(med.ravel()[k]))


def test_levelling_runs_only_where_the_cloth_misses(flat_ground, steep_ground):
    """A flat town's first re-test confirms the cloth, so no levelling pass runs; on the terraces the
    re-test moves far more than 0.1 % of the points, and levelling goes on until a pass changes little."""
    flat = flat_ground
    assert len(flat.changed) == 1 and flat.changed[0] < 0.001
    steep = steep_ground
    assert len(steep.changed) >= 2 and steep.changed[0] > 0.01
    assert steep.changed[-1] < 0.001 or len(steep.changed) == 1 + GroundConfig().passes


def test_membrane_sweeps_match_the_plain_jacobi_step():
    def plain(est, hole, sweeps):
        for _ in range(sweeps):
            p = np.pad(est, 1, mode="edge")
            est = np.where(hole, 0.25 * (p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:]), est)
        return est
    rng = np.random.default_rng(8)
    for shape in ((1, 1), (1, 6), (5, 1), (23, 31), (40, 57)):
        for share in (0.5, 0.1):                      # the dense sweeps, and the sparse ones (< 25 % holes)
            est, hole = rng.normal(size=shape), rng.random(shape) < share
            ref = plain(est, hole, 5)
            assert np.array_equal(R._relax(est, hole, 5), ref), shape
            assert np.array_equal(R._relax_sparse(est, np.nonzero(hole), 5), ref), shape


def test_fill_smooth_matches_its_reference():
    """The fill that up-samples only its holes gives the bits of the whole-raster version."""
    rng = np.random.default_rng(11)
    for shape in ((1, 7), (6, 1), (2, 2), (37, 53), (128, 96), (301, 257)):
        for share in (0.02, 0.2, 0.6, 0.97):
            a = rng.normal(size=shape).cumsum(axis=0)
            a[rng.random(shape) < share] = np.nan
            if not np.isfinite(a).any():
                continue
            assert np.array_equal(R.fill_smooth(a), R.fill_smooth_reference(a)), (shape, share)


def test_threaded_raster_helpers_match_their_references():
    from scipy import ndimage

    rng = np.random.default_rng(9)
    for shape in ((1, 1), (2, 3), (63, 5), (65, 9), (700, 40)):     # bands of 64 rows and their seams
        a = rng.normal(size=shape)
        assert np.array_equal(R.median3x3(a), ndimage.median_filter(a, size=3, mode="nearest")), shape
    g = RasterGrid(x0=0.0, y0=100.0, gsd_m=0.5, width=200, height=200)
    xy = rng.uniform(-5, 105, (200_000, 2))                           # some outside: clipped
    col, row, _ = g.world_to_index(xy[:, 0], xy[:, 1])
    assert np.array_equal(R.cell_index(g, xy), np.clip(row, 0, 199) * 200 + np.clip(col, 0, 199))
    raster = rng.normal(size=(200, 200))
    assert np.array_equal(R.sample_bilinear(raster, g, xy), R.Bilinear(g, xy)(raster))    # chunked = one pass


def test_low_outliers_cluster():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 60, (6000, 2))
    z = 0.3 * xy[:, 0] + rng.normal(0, 0.05, len(xy))          # a 17 degree slope
    cluster = np.column_stack([rng.normal(30, 1, (30, 2)), np.full(30, 0.3 * 30 - 20.0)])
    xyz = np.vstack([np.column_stack([xy, z]), cluster])
    out = low_outliers(xyz)
    assert out[-30:].all()
    assert out[:-30].sum() == 0


def test_filter_errors_hand_case():
    pred = np.array([1, 1, 0, 0, 1, 0], bool)
    ref = np.array([1, 0, 1, 0, 1, 0], bool)
    e = filter_errors(pred, ref)
    assert e["type1"] == pytest.approx(1 / 3) and e["type2"] == pytest.approx(1 / 3)
    assert e["total"] == pytest.approx(2 / 6)
    assert e["kappa"] == pytest.approx((4 / 6 - 0.5) / 0.5)


def test_fill_smooth_keeps_known_and_fills_ramp():
    yy, xx = np.mgrid[0:64, 0:80].astype(float)
    z = 0.5 * xx + 0.2 * yy
    holes = z.copy()
    holes[20:40, 30:60] = np.nan
    f = R.fill_smooth(holes)
    assert np.array_equal(f[np.isfinite(holes)], z[np.isfinite(holes)])
    assert np.abs(f - z).max() < 0.05 * 0.5 * 30   # a plane is harmonic: the membrane nearly reproduces it
    n = R.fill_nearest(holes)
    assert np.isfinite(n).all() and n[30, 31] == z[30, 29]


def test_raster_helpers_use_package_grid():
    g = RasterGrid(x0=10.0, y0=20.0, gsd_m=1.0, width=4, height=3)
    xy = np.array([[10.5, 19.5], [13.5, 17.5], [12.0, 18.0]])
    assert R.cell_index(g, xy).tolist() == [0, 2 * 4 + 3, 2 * 4 + 2]
    med = R.cell_median(g, xy[:2], np.array([1.0, 5.0]))
    assert med[0, 0] == 1.0 and med[2, 3] == 5.0 and np.isnan(med[1, 1])
    ramp = np.tile(np.arange(4.0), (3, 1))
    assert R.sample_bilinear(ramp, g, np.array([[11.0, 18.5]]))[0] == pytest.approx(0.5)


def test_hisa_ground_on_a_flat_town_and_its_limit_on_slopes(flat_als, steep_als):
    """The paper's HISA ground: the lowest dense 2 m interval. Right on a flat site; on terraced slopes
    the terrain spans many intervals and most of it is missed (why CSF is the default)."""
    hisa = GroundConfig(method="hisa")
    e = filter_errors(ground_filter(flat_als.xyz, hisa).ground, _truth(flat_als))
    assert e["total"] < 0.01 and e["type1"] < 0.01 and e["type2"] < 0.02, e
    steep = filter_errors(ground_filter(steep_als.xyz, hisa).ground, _truth(steep_als))
    assert steep["type1"] > 0.5, steep
    res = ground_filter(flat_als.xyz, hisa)
    assert np.isfinite(res.dtm).mean() > 0.9 and not (res.ground & res.low_noise).any()


@pytest.mark.parametrize("bad, msg", [
    (np.zeros((5, 3)), "needs at least 10"),
    (np.zeros((20, 2)), r"\[N, 3\]"),
    (np.vstack([np.zeros((20, 3)), [[np.nan, 0, 0]]]), "NaN"),
])
def test_bad_input(bad, msg):
    with pytest.raises(InputDataError, match=msg):
        ground_filter(bad)


def _dense_yard(seed: int = 0):
    """An image-based cloud of a yard (0.07 m spacing, 5 cm noise): terrain, a 6 m house (roof and four
    walls down to the terrain), a 1.5 m car (no terrain seen under it) and a crown 3-7 m up. Returns xyz
    and each point's part."""
    rng = np.random.default_rng(seed)

    def plane(n, lo, hi):
        return rng.uniform(lo, hi, size=(n, 3))

    terrain = plane(int(40 * 40 / 0.07**2 / 4), (0, 0, 0), (40, 40, 0))
    terrain = terrain[~((terrain[:, 0] > 10) & (terrain[:, 0] < 20) & (terrain[:, 1] > 10) & (terrain[:, 1] < 20))
                      & ~((terrain[:, 0] > 28) & (terrain[:, 0] < 32) & (terrain[:, 1] > 5) & (terrain[:, 1] < 7))]
    walls = []
    for x0, y0, x1, y1 in ((10, 10, 20, 10), (20, 10, 20, 20), (20, 20, 10, 20), (10, 20, 10, 10)):
        t, z = rng.uniform(0, 1, 4000), rng.uniform(0, 6, 4000)
        walls.append(np.column_stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), z]))
    walls = np.vstack(walls)
    roof = plane(10 * 10 * 50, (10, 10, 6), (20, 20, 6))
    car = np.vstack([plane(500, (28, 5, 0.3), (32, 5, 1.5)), plane(500, (28, 7, 0.3), (32, 7, 1.5)),
                     plane(250, (28, 5, 0.3), (28, 7, 1.5)), plane(250, (32, 5, 0.3), (32, 7, 1.5)),
                     plane(1600, (28, 5, 1.5), (32, 7, 1.5))])       # sides from its 0.3 m clearance, and top
    crown = plane(3000, (30, 28, 3), (34, 32, 7))
    parts = [terrain, walls, roof, car, crown]
    xyz = np.vstack(parts) + rng.normal(0, 0.05, size=(sum(map(len, parts)), 3))
    label = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    return xyz, label


def test_wall_feet_leave_the_ground_and_the_terrain_stays():
    """A dense cloud's wall bottoms lie within the re-test's tolerance: without the rule they are ground,
    with it (points in most bands up to 2.5 m over them) they are not, while terrain beside a car and under
    a crown stays ground."""
    xyz, part = _dense_yard()
    off = ground_filter(xyz, GroundConfig(wall_foot_height_m=0))
    on = ground_filter(xyz, GroundConfig())
    wall, terrain = part == 1, part == 0
    assert (off.ground & wall).sum() > 200, "the scene must put wall bottoms in the ground without the rule"
    assert off.wall_feet == 0 and on.wall_feet > 0
    assert (on.ground & wall).sum() < 0.1 * (off.ground & wall).sum()
    assert not (on.ground & ~off.ground).any()          # the rule only takes points out
    beside_car = terrain & (np.abs(xyz[:, 0] - 30) < 2.5) & (np.abs(xyz[:, 1] - 6) < 1.5)
    under_crown = terrain & (np.abs(xyz[:, 0] - 32) < 2) & (np.abs(xyz[:, 1] - 30) < 2)
    assert on.ground[beside_car].mean() == off.ground[beside_car].mean()
    assert on.ground[under_crown].mean() == off.ground[under_crown].mean()
    near_wall = terrain & (np.abs(np.clip(xyz[:, 0], 10, 20) - xyz[:, 0]) + np.abs(np.clip(xyz[:, 1], 10, 20) - xyz[:, 1])
                           > 0.8)
    assert (on.ground[near_wall] == off.ground[near_wall]).all()   # terrain 0.8 m from the house keeps its class
    assert on.summary()["wall_feet"] == on.wall_feet


def test_wall_feet_fast_path_matches_its_reference():
    xyz, _ = _dense_yard(1)
    keep = np.random.default_rng(2).random(len(xyz)) < 0.15      # a thinner cloud: the reference is slow
    xyz = xyz[keep]
    h = xyz[:, 2] - 0.03
    ground = h < 0.5
    found = []
    for kw in (dict(cell_m=0.2, height_m=2.5, fill=0.8), dict(cell_m=0.3, height_m=1.0, fill=0.5),
               dict(cell_m=0.2, height_m=2.5, fill=1.0)):
        fast = wall_feet(xyz, h, ground, **kw)
        assert (fast == wall_feet_reference(xyz, h, ground, **kw)).all(), kw
        assert not (fast & ~ground).any()
        found.append(int(fast.sum()))
    assert found[0] > 20 and found[1] > found[0] > found[2], found   # looser rules find more


def test_bad_config():
    with pytest.raises(InputDataError, match="wall_foot"):
        GroundConfig(wall_foot_fill=0)
    with pytest.raises(InputDataError, match="40 bands"):
        GroundConfig(wall_foot_height_m=10, wall_foot_cell_m=0.2)
    with pytest.raises(InputDataError, match="rigidness"):
        GroundConfig(rigidness=4)
    with pytest.raises(InputDataError, match="cloth_resolution_m"):
        GroundConfig(cloth_resolution_m=-1.0)
    with pytest.raises(InputDataError, match="ground.method"):
        GroundConfig(method="smrf")
    with pytest.raises(InputDataError, match="hisa_bin_m"):
        GroundConfig(method="hisa", hisa_bin_m=0)


def test_cli_ground(tmp_path, flat_als):
    import laspy

    from gsrecon.cli import main
    from gsrecon.core.io.clouds import write_las
    from gsrecon.core.io.rasters import read_geotiff

    src = tmp_path / "als.las"
    write_las(src, flat_als)
    out = tmp_path / "g"
    # the town's lidar carries its true classes: the filter is what is tested here
    assert main(["ground", str(src), "--out", str(out), "--quiet", "--classes", "ignore"]) == 0
    las = laspy.read(str(out / "ground.las"))
    assert len(las.points) == len(flat_als)
    np.testing.assert_allclose(np.asarray(las.x), flat_als.xyz[:, 0], atol=tol("las_input_order"))   # input order kept
    cls = np.asarray(las.classification)
    assert set(np.unique(cls)) <= {GROUND, OTHER, LOW_NOISE_CLASS}
    e = filter_errors(cls == GROUND, _truth(flat_als))
    assert e["total"] < 0.005
    dtm_r = read_geotiff(out / "dtm.tif")
    dtm, grid = dtm_r.array, dtm_r.grid
    assert dtm.shape == (grid.height, grid.width) and np.isfinite(dtm).mean() > 0.9
    rep = json.loads((out / "report.json").read_text())
    assert rep["points"] == len(flat_als) and rep["parameters"]["rigidness"] in (1, 2, 3)
    assert len(rep["changed_per_step"]) == 1            # flat: the first re-test confirmed the cloth
    assert "re-classified per step" in (out / "report.md").read_text()


def test_cli_ground_bad_file(tmp_path, capsys):
    from gsrecon.cli import main

    bad = tmp_path / "broken.las"
    bad.write_bytes(b"not a las file")
    assert main(["ground", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "broken.las" in err
    assert not (tmp_path / "o" / "ground.las").exists()


def test_ground_result_read_back_is_the_one_written(tmp_path, steep_als, steep_ground):
    """``read_ground`` gives back what the stage computed (the buildings stage stands on either): classes,
    low noise, the DTM to the bit, its grid and the parameters; a result of another size is refused."""
    from gsrecon.geom.ground import read_ground, write_ground

    assert steep_ground.low_noise.any() and not (steep_ground.low_noise & steep_ground.ground).any()
    write_ground(tmp_path, steep_als, steep_ground)
    back = read_ground(tmp_path, len(steep_als))
    assert np.array_equal(back.ground, steep_ground.ground)
    assert np.array_equal(back.low_noise, steep_ground.low_noise)
    assert np.array_equal(back.dtm, steep_ground.dtm, equal_nan=True) and back.grid == steep_ground.grid
    assert back.params == steep_ground.params
    with pytest.raises(InputDataError, match="another cloud"):
        read_ground(tmp_path, len(steep_als) + 1)
    with pytest.raises(InputDataError, match="not a ground result"):
        read_ground(tmp_path / "none")


@pytest.fixture(scope="module")
def bushy_als():
    """The flat town with bushes and hedges on its lawns (the lidar's classes say which points are vegetation)."""
    return synthesize_als(preset("tiny", seed=3, shrubs_per_lot=2.0, hedge_fraction=0.5))


def test_green_bushes_and_hedges_leave_the_ground_and_the_lawn_stays(tmp_path, bushy_als):
    """The cloth and its re-test take the tops of low bushes for ground; with the cloud's colours, the green
    points standing above the bare ground are low vegetation (class 3), the lawn around them (green too)
    stays ground, nothing is added to the ground, and the DTM under the bushes comes down to the terrain."""
    from gsrecon.geom.ground import LOW_VEGETATION, read_ground, write_ground
    from gsrecon.synth.scene import build_scene

    xyz, cls = bushy_als.xyz, bushy_als.fields["classification"]
    veg, terrain = np.isin(cls, [3, 4, 5]), cls == ASPRS_GROUND
    grey = ground_filter(xyz)
    green = ground_filter(xyz, rgb=bushy_als.fields["rgb"])
    assert grey.ground[veg].mean() > 0.04, "the town must put bushes in the ground of the filter alone"
    assert not grey.low_vegetation.any() and not grey.summary()["low_vegetation"]["ran"]
    assert green.ground[veg].mean() < 0.25 * grey.ground[veg].mean()
    assert (green.low_vegetation & terrain).sum() <= 1e-4 * terrain.sum()
    assert np.array_equal(green.ground, grey.ground & ~green.low_vegetation)        # only ever taken out
    assert (green.classification[green.low_vegetation] == LOW_VEGETATION).all()
    assert filter_errors(green.ground, terrain)["kappa"] > filter_errors(grey.ground, terrain)["kappa"]
    assert green.summary()["low_vegetation"]["points"] == int(green.low_vegetation.sum())
    # the DTM without the bushes' points: closer to the terrain over the bushes
    town = build_scene(preset("tiny", seed=3, shrubs_per_lot=2.0, hedge_fraction=0.5))
    over = np.zeros(green.dtm.shape, dtype=bool)
    col, row, ok = green.grid.world_to_index(xyz[green.low_vegetation, 0], xyz[green.low_vegetation, 1])
    over[row[ok], col[ok]] = True
    rr, cc = np.nonzero(over)
    x, y = green.grid.pixel_to_world(cc, rr)
    z = town.terrain.z(np.column_stack([x, y]))
    assert np.abs(green.dtm[over] - z).mean() < 0.5 * np.abs(grey.dtm[over] - z).mean()
    # HISA's lowest interval holds the bushes too; the step takes them out of its ground the same way
    hisa = ground_filter(xyz, GroundConfig(method="hisa"))
    hisa_green = ground_filter(xyz, GroundConfig(method="hisa"), rgb=bushy_als.fields["rgb"])
    assert hisa.ground[veg].mean() > 0.04
    assert hisa_green.ground[veg].mean() < 0.25 * hisa.ground[veg].mean()
    assert np.array_equal(hisa_green.ground, hisa.ground & ~hisa_green.low_vegetation)
    write_ground(tmp_path, bushy_als, green)
    back = read_ground(tmp_path, len(bushy_als))
    assert np.array_equal(back.low_vegetation, green.low_vegetation) and np.array_equal(back.ground, green.ground)
    assert "low vegetation (green, above the bare ground" in (tmp_path / "report.md").read_text()


def test_low_vegetation_bad_input():
    from gsrecon.geom.ground.lowveg import low_vegetation

    xyz = np.random.default_rng(0).uniform(0, 10, (100, 3))
    with pytest.raises(InputDataError, match="99 colours for 100 points"):
        low_vegetation(xyz, np.zeros((99, 3)), np.ones(100, bool), noise_m=0.05)
    with pytest.raises(InputDataError, match="low_veg_window_m"):
        GroundConfig(low_veg_window_m=0)
    assert not low_vegetation(xyz, None, np.ones(100, bool), noise_m=0.05).mask.any()


def test_a_return_its_pulse_went_on_below_is_never_ground():
    """A low bush layer 0.4 m over the terrain, each pulse returning from it and again from the ground: the
    cloth and the re-test take the layer's first returns for ground, the return numbers say they are not."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0, 40, (16_000, 2))
    bush = (np.abs(xy[:, 0] - 20) < 5) & (np.abs(xy[:, 1] - 20) < 5)
    ground_z = 0.02 * xy[:, 0] + rng.normal(0, 0.03, len(xy))
    first = np.column_stack([xy[bush], ground_z[bush] + 0.4 + rng.normal(0, 0.05, bush.sum())])
    xyz = np.vstack([np.column_stack([xy, ground_z]), first])
    n = len(xy)
    rn = np.concatenate([np.where(bush, 2, 1), np.ones(len(first))]).astype(np.uint8)
    nr = np.concatenate([np.where(bush, 2, 1), np.full(len(first), 2)]).astype(np.uint8)
    layer = np.arange(len(xyz)) >= n
    plain = ground_filter(xyz)
    told = ground_filter(xyz, returns=(rn, nr))
    assert plain.ground[layer].mean() > 0.5, "the layer must pass the filter by height"
    assert not told.ground[layer].any() and told.not_last == int(plain.ground[layer].sum())
    assert np.array_equal(told.ground[~layer], plain.ground[~layer])
    assert told.summary()["not_last_returns"] == told.not_last
    assert np.array_equal(ground_filter(xyz, GroundConfig(last_returns=False), returns=(rn, nr)).ground, plain.ground)
    assert np.array_equal(ground_filter(xyz, returns=(np.ones(len(xyz)), np.ones(len(xyz)))).ground, plain.ground)
