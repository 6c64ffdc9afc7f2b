"""HISA ground (gaussian-splatting-buildings-cfd §2.3.1): the lowest dense height interval is the ground."""

from __future__ import annotations

import time

import numpy as np

from gsrecon.geom import raster as R
from gsrecon.geom.ground.config import GroundConfig, GroundResult
from gsrecon.geom.ground.lowveg import configured_low_vegetation
from gsrecon.geom.ground.retest import (
    dtm_from_ground,
)
from gsrecon.geom.ground.rule import choose_parameters, ground_noise


def hisa_ground(xyz: np.ndarray, bin_m: float = 2.0, min_fraction: float = 0.01, tile_m: float = 0.0) -> np.ndarray:
    """HISA ground (gaussian-splatting-buildings-cfd §2.3.1): the points of the lowest ``bin_m`` z interval
    that holds at least ``min_fraction`` of the points (sparser intervals below it are noise). One
    histogram for the cloud (``tile_m`` 0, the paper's: flat sites), or one per ``tile_m`` square."""
    ground = np.zeros(len(xyz), dtype=bool)
    if tile_m > 0:
        ij = np.floor((xyz[:, :2] - xyz[:, :2].min(axis=0)) / tile_m).astype(np.int64)
        _, tile = np.unique(ij, axis=0, return_inverse=True)
        groups = [np.flatnonzero(tile.ravel() == t) for t in range(int(tile.max()) + 1)]
    else:
        groups = [np.arange(len(xyz))]
    for idx in groups:
        k, counts = R.height_bins(xyz[idx, 2], bin_m)
        dense = np.flatnonzero(counts >= max(1, min_fraction * len(idx)))
        if len(dense):
            ground[idx[k == dense[0]]] = True
    return ground


def hisa_filter(xyz: np.ndarray, cfg: GroundConfig, keep: np.ndarray, low: np.ndarray, secs: dict,
                 spacing_m: float, rgb: np.ndarray | None = None) -> GroundResult:
    t = time.perf_counter()
    params = choose_parameters(xyz[keep], cfg, spacing_m=spacing_m)
    secs["parameters"] = time.perf_counter() - t
    t = time.perf_counter()
    ground = np.zeros(len(xyz), dtype=bool)
    ground[np.flatnonzero(keep)] = hisa_ground(xyz[keep], cfg.hisa_bin_m, cfg.hisa_min_fraction, cfg.hisa_tile_m)
    secs["hisa"] = time.perf_counter() - t
    if rgb is not None and cfg.low_vegetation:         # the step's heights in sigmas of this ground's own noise
        noise = ground_noise(xyz, ground, 2 * params.retest_cell_m)
    else:
        noise = params.noise_m
    lv = configured_low_vegetation(xyz, rgb, ground, cfg, noise, spacing_m, secs)
    ground &= ~lv.mask
    t = time.perf_counter()
    grid = R.grid_for(xyz, cfg.dtm_gsd_m, margin_cells=0)
    dtm = dtm_from_ground(xyz, ground, grid) if ground.any() else np.full((grid.height, grid.width), np.nan)
    secs["dtm"] = time.perf_counter() - t
    return GroundResult(ground=ground, low_noise=low, dtm=dtm, grid=grid, params=params, seconds=secs,
                        low_vegetation=lv.mask, low_vegetation_info=lv.info)
