"""Point clouds onto rasters: per-cell statistics, hole filling, bilinear sampling, slope.

Every raster here is a :class:`~gsrecon.core.frames.RasterGrid` array (row 0 at the top, north up),
the convention of the whole package, so a DTM made by the ground filter is the DTM the back end reads.
"""

from __future__ import annotations

import numpy as np

from gsrecon.core.frames import RasterGrid
from gsrecon.core.runtime import num_threads


def bounds(xyz: np.ndarray, dims: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(min, max) of the first ``dims`` columns; column by column, which is 5x faster than
    ``min(axis=0)`` on an [N, 3] array."""
    return (np.array([xyz[:, i].min() for i in range(dims)]),
            np.array([xyz[:, i].max() for i in range(dims)]))


def grid_for(xyz: np.ndarray, cell_m: float, margin_cells: int = 1) -> RasterGrid:
    """The grid of ``cell_m`` pixels covering the points' xy box plus ``margin_cells`` on each side."""
    lo, hi = bounds(xyz)
    lo = lo - margin_cells * cell_m
    hi = hi + margin_cells * cell_m
    return RasterGrid.covering(lo[0], lo[1], hi[0], hi[1], cell_m)


def map_chunks(fn, n: int, chunk: int = 1 << 15) -> None:
    """``fn(slice)`` for consecutive slices of ``range(n)``, on ``$GSRECON_NUM_THREADS`` threads. For
    work that writes disjoint slices of its outputs and spends its time in numpy (which releases the GIL):
    the result is the sequential one, bit for bit, in 1.6x less time on 2 cores."""
    from concurrent.futures import ThreadPoolExecutor

    parts = [slice(i, min(i + chunk, n)) for i in range(0, n, chunk)]
    workers = min(num_threads(), len(parts))
    if workers <= 1:
        for part in parts:
            fn(part)
        return
    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(fn, parts):
            pass


def cell_index(grid: RasterGrid, xy: np.ndarray) -> np.ndarray:
    """Flat pixel index of each point (points outside the grid are clipped to its border).

    Same pixels as ``grid.world_to_index``; in chunks of in-place operations on all threads, because
    the ground filter calls it on every point of clouds of millions."""
    out = np.empty(len(xy), dtype=np.int64)

    def part(sl: slice) -> None:
        col = np.subtract(xy[sl, 0], grid.x0)
        col /= grid.gsd_m
        np.floor(col, out=col)
        np.clip(col, 0, grid.width - 1, out=col)
        row = np.subtract(grid.y0, xy[sl, 1])
        row /= grid.gsd_m
        np.floor(row, out=row)
        np.clip(row, 0, grid.height - 1, out=row)
        row *= grid.width
        row += col
        out[sl] = row

    map_chunks(part, len(xy), 1 << 16)
    return out


def cell_median(grid: RasterGrid, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Per-pixel median of ``z`` (lower median for even counts); NaN where a pixel holds no point."""
    return SortedCells(grid, xy, z).median(np.ones(len(z), dtype=bool))


def cell_count(grid: RasterGrid, xy: np.ndarray) -> np.ndarray:
    return np.bincount(cell_index(grid, xy), minlength=grid.height * grid.width).reshape(grid.height, grid.width)


def _relax(est: np.ndarray, hole: np.ndarray, sweeps: int, where: tuple | None = None) -> np.ndarray:
    """Jacobi sweeps of the 4-neighbour mean on the hole pixels (a discrete membrane); edges replicated.

    Where holes are a minority (the re-test DTMs: a few per cent of the pixels) only they are read and
    written (:func:`_relax_sparse`; ``where``: ``np.nonzero(hole)`` when the caller has it); the same
    sums in the same order, so both give the same bits."""
    if where is None and hole.sum() * 4 < hole.size:
        where = np.nonzero(hole)
    if where is not None and len(where[0]) * 4 < hole.size:
        return _relax_sparse(est, where, sweeps)
    return _relax_dense(est, hole, sweeps)


def _relax_dense(est: np.ndarray, hole: np.ndarray, sweeps: int) -> np.ndarray:
    """:func:`_relax` on the whole raster (padded views, the hole pixels written)."""
    p = np.pad(est, 1, mode="edge")
    inner = p[1:-1, 1:-1]
    avg = np.empty_like(est)
    for _ in range(sweeps):
        np.add(p[:-2, 1:-1], p[2:, 1:-1], out=avg)
        avg += p[1:-1, :-2]
        avg += p[1:-1, 2:]
        avg *= 0.25
        np.copyto(inner, avg, where=hole)
        p[0, 1:-1], p[-1, 1:-1] = p[1, 1:-1], p[-2, 1:-1]
        p[:, 0], p[:, -1] = p[:, 1], p[:, -2]
    return inner.copy()


def _relax_sparse(est: np.ndarray, where: tuple, sweeps: int) -> np.ndarray:
    """:func:`_relax` on the hole pixels ``where`` (row and column indices) alone: their four neighbours
    gathered by index (clamped at the border, which is the edge replication)."""
    h, w = est.shape
    r, c = where
    flat = np.array(est).ravel()          # a copy, of est's dtype
    if not len(r):
        return flat.reshape(h, w)
    idx = r * w + c
    up, down = np.maximum(r - 1, 0) * w + c, np.minimum(r + 1, h - 1) * w + c
    left, right = idx - (c > 0), idx + (c < w - 1)
    for _ in range(sweeps):
        v = flat[up] + flat[down]
        v += flat[left]
        v += flat[right]
        v *= 0.25
        flat[idx] = v
    return flat.reshape(h, w)


def _halve(a: np.ndarray) -> np.ndarray:
    """Sums of 2x2 blocks (a zero row / column added to odd sizes)."""
    h, w = a.shape
    if h % 2 or w % 2:
        a = np.pad(a, ((0, h % 2), (0, w % 2)))
    return a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2).sum(axis=(1, 3))


def _pyramid(raster: np.ndarray) -> list:
    """(sum of known values, count of known pixels) per level, halving until no level has holes or it
    is 2 pixels wide; level 0 is the raster itself (NaN = unknown)."""
    ok = np.isfinite(raster)
    val, w = np.where(ok, raster, 0.0), ok.astype(np.float64)
    levels = [(val, w)]
    while max(val.shape) > 2 and (w == 0).any():
        val, w = _halve(val), _halve(w)
        levels.append((val, w))
    return levels


def _coarsest_fill(levels: list) -> np.ndarray:
    """The coarsest level filled: its known means, holes from their mean, then 50 membrane sweeps."""
    val, w = levels[-1]
    est = np.where(w > 0, val / np.maximum(w, 1e-12), np.nan)
    est = np.where(np.isnan(est), np.nanmean(est), est)
    return _relax(est, w == 0, 50)


def fill_smooth(raster: np.ndarray, sweeps: int = 8) -> np.ndarray:
    """Fill NaN pixels with a membrane interpolation of the known ones (push-pull pyramid + relaxation).

    Known pixels are kept exactly. Linear in the number of pixels: a multigrid-style fill that takes
    about a second for 4 M pixels where a Delaunay interpolation takes tens. Each finer level starts
    its holes from the coarser level's value (the pixel's parent) and relaxes them
    (:func:`fill_smooth_reference`: the same bits, with whole-raster up-sampling).
    """
    ok = np.isfinite(raster)
    if ok.all():
        return raster.copy()
    if not ok.any():
        return np.zeros_like(raster, dtype=np.float64)
    levels = _pyramid(raster)
    est = _coarsest_fill(levels)
    for i in range(len(levels) - 2, -1, -1):
        val, w = levels[i]
        hole = w == 0
        # known pixels: their mean (the finest level's weights are 0/1: its values as they are)
        fine = val.copy() if i == 0 else val / np.maximum(w, 1e-12)
        where = np.nonzero(hole)
        fine[where] = est[where[0] // 2, where[1] // 2]
        est = _relax(fine, hole, sweeps, where)
    return est


def fill_smooth_reference(raster: np.ndarray, sweeps: int = 8) -> np.ndarray:
    """:func:`fill_smooth` with whole-raster up-sampling and sweeps, the plain form of the same
    fill: the reference its test compares with."""
    ok = np.isfinite(raster)
    if ok.all() or not ok.any():
        return fill_smooth(raster)
    levels = _pyramid(raster)
    est = _coarsest_fill(levels)
    for val, w in reversed(levels[:-1]):
        h, wd = val.shape
        up = np.repeat(np.repeat(est, 2, axis=0), 2, axis=1)[:h, :wd]
        est = _relax_dense(np.where(w > 0, val / np.maximum(w, 1e-12), up), w == 0, sweeps)
    return np.where(ok, raster, est)


def fill_nearest(raster: np.ndarray) -> np.ndarray:
    """Fill NaN pixels with the value of the nearest known pixel."""
    ok = np.isfinite(raster)
    if ok.all() or not ok.any():
        return np.where(ok, raster, 0.0)
    from scipy import ndimage

    idx = ndimage.distance_transform_edt(~ok, return_distances=False, return_indices=True)
    return raster[idx[0], idx[1]]


def median3x3(raster: np.ndarray) -> np.ndarray:
    """``scipy.ndimage.median_filter(raster, size=3, mode="nearest")`` (the reference its test compares
    with) for rasters without NaN, by the exact column-sort method: sort each pixel's vertical triple,
    then the 3x3 median is the median of (max of the three lows, median of the three middles, min of the
    three highs). 19 element-wise min/max passes, in row bands on all threads: 4x faster than scipy's."""
    h, w = raster.shape
    p = np.pad(raster, 1, mode="edge")
    out = np.empty_like(raster)

    def band(sl: slice) -> None:
        a, b, c = p[sl.start:sl.stop, :], p[sl.start + 1:sl.stop + 1, :], p[sl.start + 2:sl.stop + 2, :]
        lo, hi = np.minimum(a, b), np.maximum(a, b)            # sort each column's triple (a, b, c)
        mid = np.minimum(hi, c)
        hi = np.maximum(hi, c)
        mid, lo = np.maximum(lo, mid), np.minimum(lo, mid)
        lows = np.maximum(np.maximum(lo[:, :-2], lo[:, 1:-1]), lo[:, 2:])
        highs = np.minimum(np.minimum(hi[:, :-2], hi[:, 1:-1]), hi[:, 2:])
        mids = _median3(mid[:, :-2], mid[:, 1:-1], mid[:, 2:])
        out[sl] = _median3(lows, mids, highs)

    map_chunks(band, h, max(64, -(-h // 8)))
    return out


def _median3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def sample_bilinear(raster: np.ndarray, grid: RasterGrid, xy: np.ndarray) -> np.ndarray:
    """Bilinear value at each (x, y), pixel centres as nodes; edge values beyond the border.
    :class:`Bilinear` in chunks of 32 k points on all threads (the same values, in cache)."""
    out = np.empty(len(xy))

    def part(sl: slice) -> None:
        out[sl] = Bilinear(grid, xy[sl])(raster)

    map_chunks(part, len(xy))
    return out


def slope(raster: np.ndarray, gsd_m: float) -> np.ndarray:
    """Gradient magnitude (rise over run, dimensionless)."""
    gy, gx = np.gradient(raster, gsd_m)
    return np.hypot(gx, gy)


class SortedCells:
    """Points sorted once by (pixel, z): per-pixel medians of any subset of them.

    The ground filter asks for the median of a changing subset of the same points many times;
    sorting once makes each request linear.
    """

    def __init__(self, grid: RasterGrid, xy: np.ndarray, z: np.ndarray):
        self.grid = grid
        key = cell_index(grid, xy)
        z = np.asarray(z, dtype=np.float64)
        self.order = _order_by_cell_then_z(key, z)
        self.key = key[self.order]
        self.z = z[self.order]

    def median(self, mask: np.ndarray) -> np.ndarray:
        """Per-pixel lower median of the points where ``mask`` is true; NaN elsewhere."""
        m = mask[self.order]
        k, zs = self.key[m], self.z[m]
        out = np.full(self.grid.height * self.grid.width, np.nan)
        if len(k):
            start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            count = np.diff(np.r_[start, len(k)])
            out[k[start]] = zs[start + (count - 1) // 2]
        return out.reshape(self.grid.height, self.grid.width)


def _order_by_cell_then_z(key: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The permutation sorting by pixel, then z: ``np.lexsort((z, key))``, computed as one argsort
    of ``key + rank-preserving fraction of z`` (3x faster on millions). The fraction keeps 2**-27 of
    the z range apart (1e-6 m over 100 m), below which near-ties may come out in either order."""
    if not len(key):
        return np.zeros(0, dtype=np.int64)
    lo, span = float(z.min()), float(np.ptp(z))
    if span == 0 or key.max() >= 2 ** 24:
        return np.lexsort((z, key))
    f = np.subtract(z, lo)
    f *= (1.0 - 2.0 ** -27) / span
    f += key
    return np.argsort(f)


def bilinear_node(grid: RasterGrid, xy: np.ndarray) -> np.ndarray:
    """Flat index of the top-left of the four pixels :class:`Bilinear` reads for each point (int32
    when the grid allows: the re-test keeps one per working point)."""
    out = np.empty(len(xy), dtype=np.int32 if grid.width * grid.height < 2 ** 31 else np.int64)

    def part(sl: slice) -> None:
        col, row = grid.world_to_pixel(xy[sl, 0], xy[sl, 1])
        c0 = np.minimum(np.floor(np.clip(col, 0, grid.width - 1)), max(grid.width - 2, 0))
        r0 = np.minimum(np.floor(np.clip(row, 0, grid.height - 1)), max(grid.height - 2, 0))
        out[sl] = r0 * grid.width + c0

    map_chunks(part, len(xy), 1 << 16)
    return out


class Bilinear:
    """Bilinear sampling of rasters on ``grid`` at fixed points (weights computed once)."""

    def __init__(self, grid: RasterGrid, xy: np.ndarray):
        self.gsd_m = grid.gsd_m
        col, row = grid.world_to_pixel(xy[:, 0], xy[:, 1])
        col = np.clip(col, 0, grid.width - 1)
        row = np.clip(row, 0, grid.height - 1)
        c0 = np.minimum(np.floor(col).astype(np.int64), max(grid.width - 2, 0))
        r0 = np.minimum(np.floor(row).astype(np.int64), max(grid.height - 2, 0))
        self.fc = col - c0
        self.fr = row - r0
        c1 = np.minimum(c0 + 1, grid.width - 1)
        r1 = np.minimum(r0 + 1, grid.height - 1)
        w = grid.width
        self.i00, self.i01, self.i10, self.i11 = r0 * w + c0, r0 * w + c1, r1 * w + c0, r1 * w + c1

    def __call__(self, raster: np.ndarray) -> np.ndarray:
        f = raster.ravel()
        a, b = f[self.i00], f[self.i10]
        top = a + self.fc * (f[self.i01] - a)
        bot = b + self.fc * (f[self.i11] - b)
        return top + self.fr * (bot - top)


def point_spacing(xyz: np.ndarray) -> float:
    """Mean point spacing sqrt(occupied area / points); the area is counted in cells twice the
    spacing of the bounding box, so that gaps (water, missing strips) do not count and cells of
    sparse clouds are not mostly empty."""
    lo, hi = bounds(xyz)
    ext = hi - lo
    cell = max(2.0 * float(np.sqrt(max(ext[0] * ext[1], 1e-6) / len(xyz))), 0.05)
    grid = RasterGrid.covering(lo[0], lo[1], hi[0], hi[1], cell)     # grid_for without a second bounds pass
    occupied = int((cell_count(grid, xyz[:, :2]) > 0).sum())
    return float(np.sqrt(occupied * cell ** 2 / len(xyz)))


def height_bins(z: np.ndarray, bin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The HISA histogram (height-interval statistics): each point's ``bin_m`` interval counted from
    min(z), and the point count of every interval."""
    k = np.floor((z - z.min()) / bin_m).astype(np.int64)
    return k, np.bincount(k)
