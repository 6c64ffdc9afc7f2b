"""The DTM and its re-test: the ground set grown and pruned against a DTM interpolated from it."""

from __future__ import annotations

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.geom import raster as R


def dtm_from_ground(xyz: np.ndarray, ground: np.ndarray, grid: RasterGrid, mode: str = "smooth") -> np.ndarray:
    """A gap-free DTM on ``grid``: per-pixel median of the ground points, holes filled.

    ``mode="smooth"`` fills holes with a membrane interpolation (the DTM users get);
    ``mode="upper"`` with the higher of that and the nearest ground value (the re-test's surface).
    """
    return fill_dtm(R.cell_median(grid, xyz[ground, :2], xyz[ground, 2]), mode)


def fill_dtm(med: np.ndarray, mode: str) -> np.ndarray:
    if not np.isfinite(med).any():
        raise InputDataError("no ground points to build a DTM from")
    smooth = R.fill_smooth(med)
    if mode == "smooth":
        return smooth
    if mode == "upper":
        return np.where(np.isfinite(med), med, np.fmax(smooth, R.fill_nearest(med)))
    raise ValueError(f"unknown DTM fill mode {mode!r}")


def retest_dtm(cells: R.SortedCells, ground: np.ndarray) -> np.ndarray:
    """The re-test's surface: per-pixel median of the ground, gaps filled upward (see the module
    docstring), then a 3x3 median filter so that a single stray point cannot carry its own pixel."""
    return R.median3x3(fill_dtm(cells.median(ground), "upper"))


def retest_round(z: np.ndarray, dtm: np.ndarray, sample: R.Bilinear, candidates: np.ndarray, *, t0: float,
                 k_above: float, k_below: float) -> tuple[np.ndarray, np.ndarray]:
    """One classification against ``dtm``: (ground, below the lower tolerance)."""
    s = sample(R.slope(dtm, sample.gsd_m))
    resid = z - sample(dtm)
    below = candidates & (resid < -(t0 + k_below * s))
    return candidates & ~below & (resid <= t0 + k_above * s), below


def retest(xyz: np.ndarray, ground: np.ndarray, *, cells: R.SortedCells, t0: float, k_above: float,
           k_below: float, iterations: int, window_px: int = 0,
           max_active: float = 0.25) -> tuple[np.ndarray, np.ndarray | None]:
    """Grow/prune ``ground`` against its own DTM (``cells``: ``xyz`` sorted on the DTM grid), until
    nothing changes or ``iterations`` rounds: (ground, its re-test DTM, or None when the rounds ran out,
    no ground is left or the DTM was last updated in windows).

    After the first round only the points whose bounds changed are classified again: a point's test
    reads the bound rasters at the four pixels around it, so points whose four pixels kept their
    bounds keep their class (the same result as classifying every point each round).

    ``window_px`` > 0: from the third round on, when the pixels whose median changed lie in at most
    ``max_active`` of the ``window_px`` tiles, the DTM is re-made only on those tiles (each group of
    touching tiles with a margin of half a tile: :func:`_windowed_dtm`). On steep terrain the late
    rounds move a front of a few hundred points up the slopes, and re-filling the whole raster for
    them is most of the filter's time; the fill of a window sees only the window, so the result is
    close to, not the same as, the whole-raster rounds (tested)."""
    g = ground.copy()
    tol = dict(t0=t0, k_above=k_above, k_below=k_below)
    bounds = node = med = dtm = None
    windowed = False
    for round_no in range(iterations):
        if not g.any():
            break
        new_med = cells.median(g)
        update = None
        if window_px > 0 and round_no >= 2:
            tiles = _active_tiles(new_med, med, window_px, max_active)
            if tiles is not None:
                update = _windowed_dtm(new_med, dtm, tiles, window_px)
        if update is None:
            dtm = R.median3x3(fill_dtm(new_med, "upper"))
            new_bounds = retest_bounds(dtm, cells.grid.gsd_m, **tol)
        else:
            windowed = True
            dtm, boxes = update
            new_bounds = (bounds[0].copy(), bounds[1].copy())
            h, w = dtm.shape
            for r0, r1, c0, c1 in boxes:
                # the box and the ring around it (their slopes read the box), from 2 pixels around
                a0, a1, b0, b1 = max(r0 - 1, 0), min(r1 + 1, h), max(c0 - 1, 0), min(c1 + 1, w)
                A0, A1, B0, B1 = max(r0 - 2, 0), min(r1 + 2, h), max(c0 - 2, 0), min(c1 + 2, w)
                lo, hi = retest_bounds(dtm[A0:A1, B0:B1], cells.grid.gsd_m, **tol)
                new_bounds[0][a0:a1, b0:b1] = lo[a0 - A0:a1 - A0, b0 - B0:b1 - B0]
                new_bounds[1][a0:a1, b0:b1] = hi[a0 - A0:a1 - A0, b0 - B0:b1 - B0]
        med = new_med
        if bounds is None:
            new = classify_points(xyz, new_bounds, cells.grid)[0]
        else:
            if node is None:
                node = R.bilinear_node(cells.grid, xyz[:, :2])
            moved = (new_bounds[0] != bounds[0]) | (new_bounds[1] != bounds[1])
            around = moved.copy()          # around[r, c]: a bound moved in pixels [r, r+1] x [c, c+1]
            around[:, :-1] |= moved[:, 1:]
            around[:-1, :] |= moved[1:, :]
            around[:-1, :-1] |= moved[1:, 1:]
            again = np.flatnonzero(around.ravel()[node])
            new = g.copy()
            new[again] = classify_points(xyz[again], new_bounds, cells.grid)[0]
        bounds = new_bounds
        if np.array_equal(new, g):
            return g, (None if windowed else dtm)
        g = new
    return g, None


def _active_tiles(med: np.ndarray, previous: np.ndarray | None, tile: int, max_active: float):
    """Tiles (bool [rows, cols] of ``tile`` pixels) holding a pixel whose median changed; None when
    they are more than ``max_active`` of all (then the whole raster is re-made)."""
    if previous is None:
        return None
    changed = ~((med == previous) | (np.isnan(med) & np.isnan(previous)))
    h, w = med.shape
    rows, cols = -(-h // tile), -(-w // tile)
    active = np.zeros((rows, cols), dtype=bool)
    r, c = np.nonzero(changed)
    active[r // tile, c // tile] = True
    return active if active.mean() <= max_active else None


def _windowed_dtm(med: np.ndarray, dtm: np.ndarray, active: np.ndarray, tile: int):
    """The re-test DTM re-made on the ``active`` tiles: each group of touching tiles is filled and
    median-filtered in its bounding box plus half a tile of margin, and its box (without the margin)
    written back. Returns (DTM, boxes (r0, r1, c0, c1) written), or None when a window holds no
    ground (then the whole raster is re-made)."""
    from scipy import ndimage

    labels, _ = ndimage.label(active, structure=np.ones((3, 3)))
    h, w = med.shape
    m = tile // 2
    out = dtm.copy()
    boxes = []
    for sl in ndimage.find_objects(labels):
        r0, r1 = sl[0].start * tile, min(sl[0].stop * tile, h)
        c0, c1 = sl[1].start * tile, min(sl[1].stop * tile, w)
        R0, R1, C0, C1 = max(r0 - m, 0), min(r1 + m, h), max(c0 - m, 0), min(c1 + m, w)
        crop = med[R0:R1, C0:C1]
        if not np.isfinite(crop).any():
            return None
        d = R.median3x3(fill_dtm(crop, "upper"))
        out[r0:r1, c0:c1] = d[r0 - R0:r1 - R0, c0 - C0:c1 - C0]
        boxes.append((r0, r1, c0, c1))
    return out, boxes


def retest_bounds(dtm: np.ndarray, gsd_m: float, *, t0: float, k_above: float,
                k_below: float) -> tuple[np.ndarray, np.ndarray]:
    """The re-test's bound rasters: ground lies in ``[dtm - (t0 + k_below s), dtm + t0 + k_above s]``."""
    s = R.slope(dtm, gsd_m)
    return dtm - (t0 + k_below * s), dtm + (t0 + k_above * s)


def classify_points(xyz: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], grid: RasterGrid,
                    candidates: np.ndarray | None = None, chunk: int = 1 << 15) -> tuple[np.ndarray, np.ndarray]:
    """:func:`retest_round` (the reference) for every point, chunk by chunk: (ground, below), with
    ``bounds`` from :func:`retest_bounds`.

    Bilinear sampling is linear, so testing ``z`` against the sampled bound rasters
    ``dtm - (t0 + k_below s)`` and ``dtm + t0 + k_above s`` is the residual test of :func:`retest_round`.
    Chunks of 32 k points keep the temporaries in cache (1.7x faster than one pass over 10 M points) and
    run on all threads (:func:`R.map_chunks`)."""
    lower, upper = bounds
    ground = np.zeros(len(xyz), dtype=bool)
    below = np.zeros(len(xyz), dtype=bool)

    def part(sl: slice) -> None:
        sample = R.Bilinear(grid, xyz[sl, :2])
        z = xyz[sl, 2]
        below[sl] = z < sample(lower)
        ground[sl] = ~below[sl] & (z <= sample(upper))

    R.map_chunks(part, len(xyz), chunk)
    if candidates is None:
        return ground, below
    return ground & candidates, below & candidates
