"""Low vegetation among the ground of a coloured cloud: green ground points that stand above the bare
ground around them (bushes, hedges, ground cover) are ASPRS class 3, not ground.

The cloth and its re-test accept what lies within their tolerance of the terrain (0.3-0.5 m and more on
slopes), and on an image-based cloud a bush is a smooth bump that the re-test's DTM follows. Colour tells
vegetation from terrain only in part — a lawn is green and is the terrain — so the rule is colour *and*
height:

1. **The bare ground**: the median of the ground points in each cell (``cell_m``), then a grey-scale
   opening of that raster (a minimum, then a maximum filter, both ``window_m`` square). An opening keeps
   every surface that is flat, sloped or concave at the window's scale — the terrain — and removes bumps
   narrower than the window (the morphological filter of Zhang et al. 2003, with one window). The median,
   not the lowest point: the lowest of many noisy points lies several sigmas under the surface, and the
   lawn's own noise would then read as height.
2. **Height above it**: each ground point's z minus the bare ground there (bilinear). On a lawn this is
   the cloud's noise about the surface.
3. **Low vegetation**: a ground point whose VDVI (green) is above ``vdvi_min`` and whose height is above
   ``max(min_height_m, noise_factor x noise)``, ``noise`` the ground's robust vertical noise that the
   parameter rule measured. Grey and red points (paths, kerbs, roofs) are never re-classified: the step
   only ever takes points out of the ground.

Wider patches of low vegetation than ``window_m`` stay ground (their inside has no bare ground within
the window); grass is ground (it is the terrain's surface).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.geom import raster as R
from gsrecon.geom.candidates import vdvi
from gsrecon.geom.ground.config import GroundConfig


CELL_M = 0.5     # the bare ground's cells, at least (twice the point spacing where that is more)


@dataclasses.dataclass(frozen=True)
class LowVegetation:
    mask: np.ndarray            # bool per input point: taken out of the ground as low vegetation
    info: dict                  # what the report shows: the height threshold, the green ground points, ...

    @classmethod
    def none(cls, n: int, why: str) -> "LowVegetation":
        return cls(np.zeros(n, dtype=bool), {"points": 0, "ran": False, "reason": why})


def bare_ground(xyz: np.ndarray, ground: np.ndarray, cell_m: float, window_m: float):
    """The bare-ground raster (:func:`low_vegetation` step 1) and its grid: NaN where no ground point lies
    within the window."""
    from scipy import ndimage

    g = xyz[ground]
    grid = R.grid_for(g, cell_m)
    med = R.cell_median(grid, g[:, :2], g[:, 2])
    med[~np.isfinite(med)] = np.inf                         # no ground point in the cell: no say in the minimum
    k = max(1, int(round(window_m / cell_m)) | 1)          # an odd number of cells
    eroded = ndimage.minimum_filter(med, size=k, mode="nearest")
    eroded[~np.isfinite(eroded)] = -np.inf                  # no ground within the window: nothing to dilate
    opened = ndimage.maximum_filter(eroded, size=k, mode="nearest")
    opened[~np.isfinite(opened)] = np.nan
    return opened, grid


def low_vegetation(xyz: np.ndarray, rgb: np.ndarray | None, ground: np.ndarray, *, noise_m: float,
                   cell_m: float = 0.5, window_m: float = 3.0, min_height_m: float = 0.15,
                   noise_factor: float = 5.0, vdvi_min: float = 0.05) -> LowVegetation:
    """The ground points of ``xyz`` that are low vegetation (the module's rule). ``rgb``: the cloud's
    colours ([N, 3], any scale); without them nothing is re-classified."""
    n = len(xyz)
    if rgb is None:
        return LowVegetation.none(n, "the cloud has no colours")
    rgb = np.asarray(rgb)
    if rgb.shape != (n, 3):
        raise InputDataError(f"low vegetation: {rgb.shape[0] if rgb.ndim else 0} colours for {n} points")
    ground = np.asarray(ground, dtype=bool)
    if ground.sum() < 10:
        return LowVegetation.none(n, "fewer than 10 ground points")
    gi = np.flatnonzero(ground)
    green = vdvi(rgb[gi])["green"] > vdvi_min
    threshold = max(min_height_m, noise_factor * noise_m)
    info = {"ran": True, "vdvi_min": vdvi_min, "window_m": window_m, "cell_m": cell_m, "height_m": round(threshold, 4),
            "green_ground": int(green.sum())}
    mask = np.zeros(n, dtype=bool)
    if green.any():
        bare, grid = bare_ground(xyz, ground, cell_m, window_m)
        cand = gi[green]
        h = xyz[cand, 2] - R.sample_bilinear(bare, grid, xyz[cand, :2])
        mask[cand[h > threshold]] = True             # NaN (no bare ground near): stays ground
    info["points"] = int(mask.sum())
    return LowVegetation(mask, info)


def configured_low_vegetation(xyz: np.ndarray, rgb: np.ndarray | None, ground: np.ndarray, cfg: GroundConfig,
                              noise_m: float, spacing_m: float, secs: dict) -> LowVegetation:
    """:func:`low_vegetation` as the ground stage's config ``cfg`` sets it: cells of
    0.5 m or twice the point spacing, its window, heights and VDVI; the step's time added to ``secs``."""
    if not cfg.low_vegetation:
        return LowVegetation.none(len(xyz), "ground.low_vegetation is off")
    t = time.perf_counter()
    lv = low_vegetation(xyz, rgb, ground, noise_m=noise_m, cell_m=max(CELL_M, 2 * spacing_m),
                        window_m=cfg.low_veg_window_m, min_height_m=cfg.low_veg_min_height_m,
                        noise_factor=cfg.low_veg_noise_factor, vdvi_min=cfg.low_veg_vdvi)
    secs["low_vegetation"] = secs.get("low_vegetation", 0.0) + time.perf_counter() - t
    return lv
