"""Low-noise removal: points below a vertical gap at the bottom of their neighbourhood (multipath and other
below-ground returns), which would pin the inverted cloth far below the terrain."""

from __future__ import annotations

import numpy as np

from gsrecon.geom import raster as R


def stable_argsort(key: np.ndarray, n_keys: int) -> np.ndarray:
    """``np.argsort(key, kind="stable")``; keys below 2**16 sort as uint16, which numpy radix-sorts
    (3x faster on millions)."""
    return np.argsort(key.astype(np.uint16) if n_keys <= 1 << 16 else key, kind="stable")


def low_outliers(xyz: np.ndarray, cell_m: float = 10.0, gap_m: float = 2.0, max_fraction: float = 0.1) -> np.ndarray:
    """Points at the bottom of their 3x3-cell window that lie below a vertical gap of ``gap_m``.

    In each window the lowest ``max_fraction`` of the points are searched for a gap; everything of
    the centre cell at or below the highest such gap is low noise. Real ground is continuous in z
    at this scale (a 45 degree slope over 30 m fills every 2 m interval), below-ground returns are not.
    """
    n = len(xyz)
    out = np.zeros(n, dtype=bool)
    if gap_m <= 0 or n < 3:
        return out
    grid = R.grid_for(xyz, cell_m, margin_cells=0)
    nx, ny = grid.width, grid.height
    key = R.cell_index(grid, xyz)
    order = stable_argsort(key, nx * ny)
    start = np.searchsorted(key[order], np.arange(nx * ny + 1))
    z = xyz[:, 2]
    for cy in range(ny):
        for cx in range(nx):
            c = cy * nx + cx
            if start[c] == start[c + 1]:
                continue
            parts = [order[start[(cy + dy) * nx + cx + dx]:start[(cy + dy) * nx + cx + dx + 1]]
                     for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                     if 0 <= cy + dy < ny and 0 <= cx + dx < nx]
            zw = z[np.concatenate(parts)]
            m = max(1, int(max_fraction * len(zw)))
            if m + 1 >= len(zw):
                continue
            low = np.sort(np.partition(zw, m)[:m + 1])
            gaps = np.nonzero(np.diff(low) >= gap_m)[0]
            if len(gaps):
                mine = order[start[c]:start[c + 1]]
                out[mine[z[mine] <= low[gaps[-1]]]] = True
    return out
