"""The ground filter: the working subset, the cloth passes with their re-tests, and the final classes and DTM
(:func:`ground_filter`; the method is described in :mod:`gsrecon.geom.ground`)."""


from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np

from gsrecon.core.cells import one_per_cell
from gsrecon.core.errors import check_cloud
from gsrecon.core.runtime import num_threads
from gsrecon.geom import raster as R
from gsrecon.geom.classes import GROUND_CLASSES, LOW_NOISE_CLASSES
from gsrecon.geom.ground.cloth_pool import TiledCloth, cloth_tiles, fits_one_tile, start_workers
from gsrecon.geom.ground.config import GroundConfig, GroundParameters, GroundResult
from gsrecon.geom.ground.hisa import hisa_filter
from gsrecon.geom.ground.lownoise import low_outliers
from gsrecon.geom.ground.lowveg import configured_low_vegetation
from gsrecon.geom.ground.retest import (
    classify_points,
    dtm_from_ground,
    fill_dtm,
    retest,
    retest_bounds,
    retest_dtm,
)
from gsrecon.geom.ground.rule import choose_parameters, ground_noise, noise_rule
from gsrecon.geom.ground.walls import wall_feet
from gsrecon.geom.raster import point_spacing


@contextlib.contextmanager
def _timed(secs: dict, name: str):
    """Adds the time of the ``with`` block to ``secs[name]`` (steps that run once per pass add up)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        secs[name] = secs.get(name, 0.0) + time.perf_counter() - t0


WORK_CELL_M = 0.5   # the working subset: one point per cell this size (half the finest cloth of the rule)


def working_subset(xyz: np.ndarray, cfg: GroundConfig) -> np.ndarray:
    """Indices of the points the cloth, the re-test and the statistics work on: one point drawn at
    random in each 0.5 m cell (half the rule's finest cloth, 1 m; half a finer cloth set in the config),
    i.e. at most 4 points per cloth cell, unbiased in z; every point of a sparse cloud. One last round
    against the final re-test DTM classifies all points (:func:`classify_points`)."""
    if not cfg.retest:
        return np.arange(len(xyz))
    cell = WORK_CELL_M * min(1.0, cfg.cloth_resolution_m or 1.0)
    grid = R.grid_for(xyz, cell)
    return one_per_cell(R.cell_index(grid, xyz[:, :2]), np.random.default_rng(0), grid.height * grid.width)


def not_last_returns(returns: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray | None:
    """True for a lidar return after which its pulse returned again (``returns``: return number and number
    of returns per point): something lay below it, so it is not the ground. None without return numbers, or
    where they say nothing (no pulse with two returns)."""
    if returns is None or returns[0] is None or returns[1] is None:
        return None
    rn, nr = (np.asarray(r) for r in returns)
    if not (nr > 1).any():
        return None
    return (rn >= 1) & (rn < nr)


def ground_filter(xyz: np.ndarray, cfg: GroundConfig = GroundConfig(), rgb: np.ndarray | None = None,
                  returns: tuple[np.ndarray, np.ndarray] | None = None) -> GroundResult:
    """Classify ``xyz`` ([N, 3] metres, z up) into ground / other and interpolate the DTM. With the cloud's
    return numbers ``returns`` (return number, number of returns), a return its pulse went on below is not
    ground (``last_returns``); with its colours ``rgb`` the green ground points that stand above the bare
    ground are low vegetation (:mod:`~gsrecon.geom.ground.lowveg`). The DTM is made without either.

    Everything but the spacing and the last classification works on the working subset
    (:func:`working_subset`), so the cost per point of a dense cloud is a few array passes."""
    xyz = check_cloud("input", xyz, 10, "the ground filter")
    workers = num_threads()
    secs: dict[str, float] = {}
    t = time.perf_counter()
    if cfg.method == "csf":
        # the cloth workers boot (0.3 s: a fresh interpreter importing numpy and the package) while
        # this process reads the cloud; a cloud of one tile needs one
        lo, hi = R.bounds(xyz)
        start_workers(1 if fits_one_tile(hi - lo, cfg.tile_m, cfg.tile_margin_m) else workers)
    spacing = point_spacing(xyz)
    w = working_subset(xyz, cfg)
    secs["subset"] = time.perf_counter() - t

    t = time.perf_counter()
    low_w = low_outliers(xyz[w], cfg.outlier_cell_m, cfg.outlier_gap_m, cfg.outlier_max_fraction)
    low = np.zeros(len(xyz), dtype=bool)
    low[w[low_w]] = True
    occupied = xyz[w, :2]            # every occupied 0.5 m cell, for the DTM's nodata mask
    w = w[~low_w]
    secs["low_noise"] = time.perf_counter() - t
    if cfg.method == "hisa":
        return hisa_filter(xyz, cfg, ~low, low, secs, spacing, rgb)

    t = time.perf_counter()
    sub = xyz[w]
    params = choose_parameters(sub, cfg, spacing_m=spacing)
    secs["parameters"] = time.perf_counter() - t

    def clock(name: str):
        return _timed(secs, name)

    with clock("sort"):
        tiles = cloth_tiles(sub[:, :2], cfg.tile_m, max(cfg.tile_margin_m, 10 * params.cloth_resolution_m))
    tol = dict(k_above=cfg.slope_tolerance_above, k_below=cfg.slope_tolerance_below)

    def start_cloth(z: np.ndarray, p: GroundParameters) -> TiledCloth:
        """Every cloth runs in worker processes (the whole cloud as one tile when it fits in one)."""
        kw = dict(resolution=p.cloth_resolution_m, rigidness=p.rigidness, threshold=p.class_threshold_m,
                  slope_smooth=cfg.slope_smooth, iterations=cfg.cloth_iterations, time_step=cfg.time_step,
                  detrend=cfg.cloth_detrend)
        with clock("cloth"):
            return TiledCloth(np.column_stack([sub[:, :2], z]), tiles=tiles, workers=max(workers, 1), **kw)

    def cloth(z: np.ndarray, p: GroundParameters) -> np.ndarray:
        run = start_cloth(z, p)
        with clock("cloth"):
            return run.result()

    last_dtm = None      # the re-test DTM of the current ground, when the last re-test converged

    def test(g: np.ndarray, p: GroundParameters) -> np.ndarray:
        nonlocal last_dtm
        if not cfg.retest:
            return g
        with clock("retest"):
            g, last_dtm = retest(sub, g, cells=rcells, t0=p.height_tolerance_m, iterations=cfg.retest_iterations,
                                 window_px=cfg.retest_window_px, **tol)
        return g

    first = start_cloth(sub[:, 2], params)
    # while the workers run the first cloth: what does not depend on its classes (on two cores with
    # one tile, or with the last tiles' turn, the second core would idle)
    with clock("sort"):
        from scipy import ndimage  # 0.5 s to import, once per process

        rgrid = R.grid_for(sub, params.retest_cell_m)
        rcells = R.SortedCells(rgrid, sub[:, :2], sub[:, 2])
        grid = R.grid_for(xyz, cfg.dtm_gsd_m, margin_cells=0)
        dcells = R.SortedCells(grid, sub[:, :2], sub[:, 2])     # the output DTM's (and often the noise's) cells
    with clock("dtm"):              # the output DTM's nodata: farther than dtm_max_gap_m from any point
        far = ndimage.distance_transform_edt(R.cell_count(grid, occupied) == 0) * cfg.dtm_gsd_m > cfg.dtm_max_gap_m
    with clock("cloth"):
        g0 = first.result()
    g = test(g0, params)
    changed = [float((g != g0).mean())]      # share of the working points each step re-classified
    if cfg.height_tolerance_m is None or cfg.class_threshold_m is None:
        with clock("noise"):
            noise = ground_noise(sub, g, 2 * params.retest_cell_m, cells=dcells)
        params = dataclasses.replace(params, **noise_rule(cfg, noise))

    lcells = lsample = None          # the levelling DTM's point lookups, made when a pass first runs
    for _ in range(cfg.passes):
        # levelling stops once a step changes fewer than pass_change_stop of the points; the first
        # re-test is such a step: when it confirms the cloth, the cloth already follows the terrain
        if not g.any() or (cfg.retest and changed[-1] < cfg.pass_change_stop):
            break
        with clock("level"):
            if lcells is None:
                lgrid = R.grid_for(sub, cfg.level_cell_m)
                lcells, lsample = R.SortedCells(lgrid, sub[:, :2], sub[:, 2]), R.Bilinear(lgrid, sub[:, :2])
            trend = ndimage.uniform_filter(fill_dtm(lcells.median(g), "smooth"), cfg.level_smooth_cells,
                                           mode="nearest")
            levelled = sub[:, 2] - lsample(trend)
        previous, g = g, test(cloth(levelled, params), params)
        changed.append(float((previous != g).mean()))

    t = time.perf_counter()
    ground = np.zeros(len(xyz), dtype=bool)
    below = np.zeros(len(xyz), dtype=bool)
    feet = 0
    if not cfg.retest:
        ground[w] = g
    elif g.any():
        dtm = last_dtm if last_dtm is not None else retest_dtm(rcells, g)
        ground, below = classify_points(xyz, retest_bounds(dtm, rgrid.gsd_m, t0=params.height_tolerance_m, **tol),
                                        rgrid, ~low)
        if cfg.wall_foot_height_m > 0:
            with clock("wall_feet"):
                foot = wall_feet(xyz[~low], xyz[~low, 2] - R.sample_bilinear(dtm, rgrid, xyz[~low, :2]),
                                 ground[~low], cell_m=cfg.wall_foot_cell_m, height_m=cfg.wall_foot_height_m,
                                 fill=cfg.wall_foot_fill)
                ground[np.flatnonzero(~low)[foot]] = False
                feet = int(foot.sum())
    secs["classify"] = time.perf_counter() - t - secs.get("wall_feet", 0.0)

    not_last = not_last_returns(returns) if cfg.last_returns else None
    n_not_last = 0
    if not_last is not None:
        n_not_last = int((ground & not_last).sum())
        ground &= ~not_last
        g = g & ~not_last[w]
    lv = configured_low_vegetation(xyz, rgb, ground, cfg, params.noise_m, spacing, secs)
    ground &= ~lv.mask
    g = g & ~lv.mask[w]

    with clock("dtm"):
        if ground.any():
            # from the working subset: one random point per half-cloth cell, as unbiased as all of them
            dtm = fill_dtm(dcells.median(g), "smooth") if cfg.retest else dtm_from_ground(xyz, ground, grid)
            dtm[far] = np.nan
        else:
            dtm = np.full((grid.height, grid.width), np.nan)
    return GroundResult(ground=ground, low_noise=low | below, dtm=dtm, grid=grid, params=params, seconds=secs,
                        changed=changed, wall_feet=feet, not_last=n_not_last, low_vegetation=lv.mask,
                        low_vegetation_info=lv.info)


def ground_from_classes(xyz: np.ndarray, classes: np.ndarray, cfg: GroundConfig = GroundConfig()) -> GroundResult:
    """The ground result of a cloud its provider classified: class 2 is the ground, class 7 low noise; the
    DTM is the per-pixel median of the ground points, gaps filled, nodata farther than ``dtm_max_gap_m``
    from any point (as :func:`ground_filter`'s). The parameters record the spacing; the cloth's are None."""
    from scipy import ndimage

    xyz = check_cloud("input", xyz, 10, "the ground stage")
    t = time.perf_counter()
    ground = np.isin(classes, GROUND_CLASSES)
    low = np.isin(classes, LOW_NOISE_CLASSES)
    grid = R.grid_for(xyz, cfg.dtm_gsd_m, margin_cells=0)
    dtm = dtm_from_ground(xyz, ground, grid)
    far = ndimage.distance_transform_edt(R.cell_count(grid, xyz[~low, :2]) == 0) * cfg.dtm_gsd_m > cfg.dtm_max_gap_m
    dtm[far] = np.nan
    params = GroundParameters(point_spacing(xyz), None, None, None, 0, None, None, None)   # no cloth ran
    return GroundResult(ground=ground, low_noise=low & ~ground, dtm=dtm, grid=grid, params=params,
                        seconds={"classes": time.perf_counter() - t})
