"""Wall feet: ground points at the foot of a vertical surface, taken back out of the ground.

A point within the re-test's tolerance of the DTM is ground by height alone, and so are the lowest
points of every wall: in a dense image-based cloud the wall runs down to the terrain, and its bottom
0.1-0.6 m lie within the tolerance that the cloud's noise asks for. No surface normal tells them apart
there (a noisy cloud's terrain has steep normals too). What does is the column above: terrain has open
sky over it, or a canopy metres up, while a wall foot has the wall standing on it, points in nearly
every height band up to storey height within a few decimetres across.

Rule (:func:`wall_feet`): a ground point is a wall foot when, over the square of 3 x 3 cells of
``wall_foot_cell_m`` around its own, the height bands of ``wall_foot_cell_m`` above its own band, up to
``wall_foot_height_m`` above it, hold points in at least ``wall_foot_fill`` of them. Cars, low walls and
hedge tops stop below 2 m; a sparse airborne cloud samples walls too thinly to fill the bands, so the
rule only acts where walls are seen. Heights are taken above the DTM, so a point's band and its
neighbours' agree on sloping ground. :func:`wall_feet_reference` is the same rule point by point.
"""

from __future__ import annotations

import math

import numpy as np

BAND_OFFSET = 16        # band 0 lies 16 bands below the DTM; bands beyond 63 are not counted


def n_bands(height_m: float, cell_m: float) -> int:
    """Bands over a point that the rule reads: ``height_m`` in bands of ``cell_m``, at least one."""
    return max(1, int(round(height_m / cell_m)))


def _cells_and_bands(xyz: np.ndarray, h: np.ndarray, cell_m: float):
    lo = xyz[:, :2].min(axis=0)
    ij = np.floor((xyz[:, :2] - lo) / cell_m).astype(np.int64)
    band = np.floor(h / cell_m).astype(np.int64) + BAND_OFFSET
    return ij, band


def wall_feet(xyz: np.ndarray, h: np.ndarray, ground: np.ndarray, *, cell_m: float, height_m: float,
              fill: float) -> np.ndarray:
    """Which ``ground`` points (bool [N]) are wall feet, by the rule of the module docstring; ``h`` [N]: every
    point's height above the DTM. One bit mask of occupied bands per cell (64 bands), OR-ed over the 3 x 3
    cells, read at each ground point: O(N)."""
    n = n_bands(height_m, cell_m)
    need = int(math.ceil(fill * n - 1e-9))
    ij, band = _cells_and_bands(xyz, h, cell_m)
    occ = (band >= 0) & (band < 64)
    nx, ny = (ij.max(axis=0) + 3) if len(ij) else (3, 3)
    mask = np.zeros((nx, ny), dtype=np.uint64)
    np.bitwise_or.at(mask, (ij[occ, 0] + 1, ij[occ, 1] + 1), np.left_shift(np.uint64(1), band[occ].astype(np.uint64)))
    near = mask.copy()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            if dx or dy:
                near[1:-1, 1:-1] |= mask[1 + dx:nx - 1 + dx, 1 + dy:ny - 1 + dy]
    q = np.flatnonzero(ground & (band >= 0) & (band + n < 64))
    window = np.uint64((1 << n) - 1)
    above = (near[ij[q, 0] + 1, ij[q, 1] + 1] >> (band[q] + 1).astype(np.uint64)) & window
    count = np.bitwise_count(above)
    out = np.zeros(len(xyz), dtype=bool)
    out[q[count >= need]] = True
    return out


def wall_feet_reference(xyz: np.ndarray, h: np.ndarray, ground: np.ndarray, *, cell_m: float, height_m: float,
                        fill: float) -> np.ndarray:
    """:func:`wall_feet` point by point (the reference its test compares with): for each ground point the
    bands of the points in its 3 x 3 cells, counted in Python sets."""
    n = n_bands(height_m, cell_m)
    need = int(math.ceil(fill * n - 1e-9))
    ij, band = _cells_and_bands(xyz, h, cell_m)
    bands_of: dict[tuple[int, int], set] = {}
    for (i, j), b in zip(ij.tolist(), band.tolist()):
        if 0 <= b < 64:
            bands_of.setdefault((i, j), set()).add(b)
    out = np.zeros(len(xyz), dtype=bool)
    for p in np.flatnonzero(ground):
        b0 = int(band[p])
        if b0 < 0 or b0 + n >= 64:
            continue
        i, j = int(ij[p, 0]), int(ij[p, 1])
        seen = set()
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                seen |= bands_of.get((i + di, j + dj), set())
        out[p] = sum((b0 + k) in seen for k in range(1, n + 1)) >= need
    return out
