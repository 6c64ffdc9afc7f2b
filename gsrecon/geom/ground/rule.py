"""The parameter rule: cloth resolution from the point spacing, rigidness from the terrain slope, tolerances
from the vertical noise of the ground; one rule for every cloud (docs/ground.md)."""

from __future__ import annotations

import numpy as np

from gsrecon.geom import raster as R
from gsrecon.geom.ground.config import GroundConfig, GroundParameters
from gsrecon.geom.ground.retest import (
    fill_dtm,
)
from gsrecon.geom.raster import point_spacing


def terrain_slope_p90(xyz: np.ndarray, cell_m: float = 5.0, max_points: int = 1_000_000) -> float:
    """90th percentile slope of the per-cell minimum surface: relief without objects, roughly.
    Clouds above ``max_points`` are sampled (a 5 m cell still holds dozens of points)."""
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(0).integers(0, len(xyz), max_points)]
    grid = R.grid_for(xyz, cell_m, margin_cells=0)
    key = R.cell_index(grid, xyz[:, :2])
    zmin = np.full(grid.height * grid.width, np.inf)
    np.minimum.at(zmin, key, xyz[:, 2])
    zmin = np.where(np.isfinite(zmin), zmin, np.nan).reshape(grid.height, grid.width)
    if np.isfinite(zmin).sum() < 4:
        return 0.0
    s = R.slope(R.fill_smooth(zmin), cell_m)[np.isfinite(zmin)]
    return float(np.percentile(s, 90))


def choose_parameters(xyz: np.ndarray, cfg: GroundConfig, noise_m: float = 0.1,
                      spacing_m: float | None = None) -> GroundParameters:
    """One rule for every cloud (documented in docs/ground.md):

    - cloth resolution = 1 m on steep terrain (90th percentile slope > 0.15), else max(1 m, spacing / 2):
      1 m resolves the terrain features that matter and keeps dense UAV clouds fast; a coarser cloth
      cannot follow steep slopes (on the ISPRS samples 1.2 m instead of 1 m doubles the error of the
      steep sparse samples), but on gentle terrain sparse clouds get one so each cloth cell keeps points;
    - rigidness 1 when the 90th percentile terrain slope exceeds 0.15 (8.5 deg), 2 above 0.05, else 3;
    - class threshold = max(0.5 m, 5 sigma), re-test tolerance t0 = max(0.3 m, 3 sigma), with sigma
      the vertical noise of the ground (``noise_m``: from the caller, or measured after the first pass);
    - re-test cell = clip(spacing, 0.5 m, 1 m).
    """
    spacing = point_spacing(xyz) if spacing_m is None else spacing_m
    slope90 = terrain_slope_p90(xyz)
    rig = cfg.rigidness or (1 if slope90 > 0.15 else 2 if slope90 > 0.05 else 3)
    return GroundParameters(
        spacing_m=spacing, slope_p90=slope90,
        cloth_resolution_m=cfg.cloth_resolution_m or (1.0 if slope90 > 0.15 else max(1.0, 0.5 * spacing)),
        rigidness=int(rig),
        retest_cell_m=cfg.retest_cell_m or float(np.clip(spacing, 0.5, 1.0)),
        **noise_rule(cfg, noise_m))


def noise_rule(cfg: GroundConfig, noise_m: float) -> dict:
    return {"noise_m": float(noise_m),
            "class_threshold_m": cfg.class_threshold_m or max(0.5, 5 * noise_m),
            "height_tolerance_m": cfg.height_tolerance_m or max(0.3, 3 * noise_m)}


def ground_noise(xyz: np.ndarray, ground: np.ndarray, cell_m: float, max_points: int = 1_000_000,
                 cells: R.SortedCells | None = None) -> float:
    """Robust vertical noise of the ground: 1.4826 MAD of the ground points about their own DTM
    (``cell_m`` pixels, bilinear; ``cells``: ``xyz`` already sorted on such a grid). Includes terrain
    roughness below the cell size."""
    if ground.sum() < 10:
        return 0.1
    if cells is None or cells.grid.gsd_m != cell_m:
        cells = R.SortedCells(R.grid_for(xyz, cell_m), xyz[:, :2], xyz[:, 2])
    grid = cells.grid
    dtm = fill_dtm(cells.median(ground), "smooth")
    g = np.flatnonzero(ground)
    g = g[::-(-len(g) // max_points)]        # residuals of at most a million points: a MAD that is 0.1 % sure
    d = xyz[g, 2] - R.sample_bilinear(dtm, grid, xyz[g, :2])
    return float(1.4826 * np.median(np.abs(d - np.median(d))))
