"""Ground / non-ground classification of airborne or UAV point clouds, and the DTM.

The cloth itself is the maintained ``cloth-simulation-filter`` package (Zhang et al. 2016). Around it,
three things of our own make it hold on real, steep terrain without per-site tuning:

1. **Low-noise removal** first: points lying below a vertical gap of ``outlier_gap_m`` at the bottom
   of their 3x3-cell neighbourhood (multipath and other below-ground returns). A single such
   cluster pins the inverted cloth far below the terrain and costs CSF a whole region.
2. **Levelling passes**: CSF is re-run on the cloud minus a smooth DTM made from the previous
   pass's ground. The cloth then only has to follow the residual relief; on steep terrain a rigid
   cloth hangs between ridges and loses 30-50 % of the ground in one pass.
3. **DTM re-test**: the ground set is grown and pruned against a DTM interpolated from it: a point is
   ground when ``-(t0 + k_below * s) <= z - DTM <= t0 + k_above * s``, with ``s`` the DTM slope there.
   The DTM used for this test fills gaps with the higher of a membrane interpolation and the nearest
   ground value, so both concave (valley bottoms) and convex (ridges, terrace edges) gaps end up
   *above* their missing ground points and are accepted from below, where objects never are.

The data-driven parameter rule (:func:`choose_parameters`) sets the cloth resolution from the
point spacing, the rigidness from the terrain slope and the tolerances from the vertical noise;
it is one rule for every cloud, recorded in the result.

``method="hisa"`` is the alternative of gaussian-splatting-buildings-cfd §2.3.1 (:func:`hisa_ground`): the
lowest dense 2 m height interval is the ground — fast and exact on flat sites, wrong wherever the terrain
spans more than one interval (then per tile, ``hisa_tile_m``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time

import numpy as np

from gsrecon.core.errors import InputDataError, check_cloud
from gsrecon.core.frames import RasterGrid
from gsrecon.geom import raster as R

GROUND, OTHER = 2, 1   # ASPRS classes written to ground.las


@dataclasses.dataclass(frozen=True)
class GroundConfig:
    method: str = "csf"                     # csf (the cloth, levelled and re-tested) or hisa (lowest interval)
    hisa_bin_m: float = 2.0                 # hisa: z interval (the paper's 2 m)
    hisa_min_fraction: float = 0.01         # hisa: the lowest interval holding this share of the points is ground
    hisa_tile_m: float = 0.0                # hisa: 0 = one histogram for the whole cloud (the paper's, flat
                                            # sites); > 0 = one per tile this size (terrain with relief)
    # None = chosen from the data by choose_parameters (the default for every cloud)
    cloth_resolution_m: float | None = None
    rigidness: int | None = None            # 1 steep, 2 relief, 3 flat (CSF's scale)
    class_threshold_m: float | None = None
    height_tolerance_m: float | None = None  # t0 of the DTM re-test
    slope_smooth: bool = True               # CSF's slope post-processing
    cloth_detrend: bool = True              # each cloth runs on its points minus their least-squares plane
    cloth_iterations: int = 500
    time_step: float = 0.65
    tile_m: float = 250.0                   # the cloth runs on tiles this size (plus a margin each side:
    tile_margin_m: float = 10.0             # this, and at least 10 cloth cells)
    passes: int = 3                         # levelling passes after the first CSF run; 0 = plain CSF
    pass_change_stop: float = 0.001         # stop levelling once a pass changes fewer points than this share
    level_cell_m: float = 2.0               # DTM used for levelling: cell and smoothing window
    level_smooth_cells: int = 5
    retest: bool = True                     # DTM re-test after every CSF pass
    retest_iterations: int = 10
    retest_window_px: int = 64              # late re-test rounds re-make the DTM on tiles this size around
                                            # what changed (0 = always the whole raster)
    retest_cell_m: float | None = None      # None = max(0.5, min(1, spacing))
    slope_tolerance_above: float = 0.5      # k_above (m per unit slope)
    slope_tolerance_below: float = 2.0      # k_below
    outlier_cell_m: float = 10.0            # low-noise test; outlier_gap_m 0 disables it
    outlier_gap_m: float = 2.0
    outlier_max_fraction: float = 0.1
    dtm_gsd_m: float = 1.0
    dtm_max_gap_m: float = 10.0             # DTM pixels farther than this from any point are nodata

    def __post_init__(self):
        if self.method not in ("csf", "hisa"):
            raise InputDataError(f"ground.method must be 'csf' or 'hisa', got {self.method!r}")
        if not (self.hisa_bin_m > 0 and 0 < self.hisa_min_fraction < 1 and self.hisa_tile_m >= 0):
            raise InputDataError("ground: hisa_bin_m > 0, 0 < hisa_min_fraction < 1 and hisa_tile_m >= 0 needed")
        for name in ("cloth_resolution_m", "class_threshold_m", "height_tolerance_m", "retest_cell_m"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise InputDataError(f"ground.{name} must be positive, got {v}")
        if self.rigidness is not None and self.rigidness not in (1, 2, 3):
            raise InputDataError(f"ground.rigidness must be 1, 2 or 3, got {self.rigidness}")
        if self.retest_window_px < 0 or 0 < self.retest_window_px < 8:
            raise InputDataError("ground.retest_window_px must be 0 (whole raster) or at least 8")
        if self.passes < 0 or self.retest_iterations < 1:
            raise InputDataError("ground.passes must be >= 0 and ground.retest_iterations >= 1")
        if not 0 <= self.pass_change_stop < 1:
            raise InputDataError("ground.pass_change_stop must be in [0, 1)")
        if not (self.tile_m > 0 and self.tile_margin_m > 0):
            raise InputDataError("ground.tile_m and ground.tile_margin_m must be positive")
        if not (self.dtm_gsd_m > 0 and self.level_cell_m > 0 and self.outlier_cell_m > 0):
            raise InputDataError("ground: cell sizes must be positive")


@dataclasses.dataclass(frozen=True)
class GroundParameters:
    """The parameters actually used, and the statistics they were chosen from."""

    spacing_m: float
    slope_p90: float
    noise_m: float
    cloth_resolution_m: float
    rigidness: int
    class_threshold_m: float
    height_tolerance_m: float
    retest_cell_m: float


@dataclasses.dataclass
class GroundResult:
    ground: np.ndarray          # bool per input point
    low_noise: np.ndarray       # bool per input point (removed before the cloth; never ground)
    dtm: np.ndarray             # [H, W] float64, NaN = nodata
    grid: RasterGrid
    params: GroundParameters
    seconds: dict               # per step, adding up to the filter's time: "cloth" is the time it waited
                                # for the cloth (the first one runs while this process sorts its grids)
    changed: list = dataclasses.field(default_factory=list)   # per step (re-tested cloth, each levelling
                                                               # pass): share of working points re-classified

    @property
    def classification(self) -> np.ndarray:
        return np.where(self.ground, GROUND, OTHER).astype(np.uint8)

    def summary(self) -> dict:
        n = len(self.ground)
        return {"points": int(n), "ground": int(self.ground.sum()), "other": int(n - self.ground.sum()),
                "low_noise": int(self.low_noise.sum()), "ground_share": float(self.ground.mean()) if n else 0.0,
                "parameters": dataclasses.asdict(self.params), "seconds": self.seconds,
                "changed_per_step": self.changed,
                "dtm": {**self.grid.to_json(), "valid_pixels": int(np.isfinite(self.dtm).sum()),
                        "z_min": float(np.nanmin(self.dtm)) if np.isfinite(self.dtm).any() else None,
                        "z_max": float(np.nanmax(self.dtm)) if np.isfinite(self.dtm).any() else None}}


# ---------------------------------------------------------------- low noise

def _stable_argsort(key: np.ndarray, n_keys: int) -> np.ndarray:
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
    order = _stable_argsort(key, nx * ny)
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


# ---------------------------------------------------------------- CSF

@contextlib.contextmanager
def _silenced_stdout():
    """CSF prints its progress on the C-level stdout; keep it off the user's terminal."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@dataclasses.dataclass(frozen=True)
class Cloth:
    """The simulated cloth of one CSF run: particle heights (z up, the caller's frame) on a regular grid,
    particle (0, 0) at (x0, y0), rows along +y."""

    heights: np.ndarray     # [rows, cols]
    x0: float
    y0: float
    step: float

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear cloth height under each point, as the package interpolates it to classify."""
        rows, cols = self.heights.shape
        fx = np.clip((xy[:, 0] - self.x0) / self.step, 0, cols - 1)
        fy = np.clip((xy[:, 1] - self.y0) / self.step, 0, rows - 1)
        c0 = np.minimum(fx.astype(np.int64), max(cols - 2, 0))
        r0 = np.minimum(fy.astype(np.int64), max(rows - 2, 0))
        c1, r1 = np.minimum(c0 + 1, cols - 1), np.minimum(r0 + 1, rows - 1)
        ax, ay = fx - c0, fy - r0
        h = self.heights
        top = h[r0, c0] + ax * (h[r0, c1] - h[r0, c0])
        bot = h[r1, c0] + ax * (h[r1, c1] - h[r1, c0])
        return top + ay * (bot - top)


def openmp_runtimes() -> list:
    """Every OpenMP runtime the CSF package's parallel loops may run on, as ctypes libraries: each one
    mapped into this process (libgomp, libomp, libiomp; read from ``/proc/self/maps``) and the libgomp
    the package's wheel bundles. Empty for a build without OpenMP.

    Not just the bundled copy: the package's loops bind to the first ``GOMP_parallel`` in the process's
    global scope, and torch loads its own libgomp there (``RTLD_GLOBAL``). With torch imported before the
    first cloth, the package ran on torch's runtime and its thread count (seen with ``LD_DEBUG=bindings``),
    and a pin on the bundled copy alone did nothing."""
    import glob

    import CSF

    here = os.path.dirname(os.path.abspath(CSF.__file__))
    paths = sorted(glob.glob(os.path.join(here, "cloth_simulation_filter.libs", "libgomp*")))
    try:
        with open("/proc/self/maps") as maps:
            for line in maps:
                path = line.rsplit(None, 1)[-1]
                if path.startswith("/") and os.path.basename(path).startswith(("libgomp", "libomp", "libiomp")):
                    paths.append(path)
    except OSError:                 # not Linux: the bundled copy, else the system's
        import ctypes.util

        paths += [p for p in [ctypes.util.find_library("gomp")] if p]
    libs = []
    for path in dict.fromkeys(paths):
        lib = _OPENMP.get(path)
        if lib is None:
            lib = _OPENMP[path] = _load_openmp(path)
        if lib:
            libs.append(lib)
    return libs


def _load_openmp(path: str):
    import ctypes

    try:
        lib = ctypes.CDLL(path)     # a runtime already mapped: the same one (dlopen matches the file)
        lib.omp_set_num_threads, lib.omp_get_max_threads     # noqa: B018 - both must exist
    except (OSError, AttributeError):
        return False
    return lib


_OPENMP: dict = {}


@contextlib.contextmanager
def one_cloth_thread():
    """Run the CSF package on one OpenMP thread inside the block (the previous counts are restored).

    The package's parallel constraint loop moves particles that its neighbours' threads move too, so
    with several threads the cloth depends on the thread count and, in a few dozen points, on the run
    (up to 0.7 m of cloth height on a steep test cloud with 1 against 3 threads). With one thread it is
    the same on every machine. The count is set on every runtime of :func:`openmp_runtimes` (it is the
    calling thread's setting: other threads' torch work keeps its own). The filter gets its parallelism
    from running cloth tiles in worker processes instead (:func:`csf_tiled`)."""
    libs = openmp_runtimes()
    before = [lib.omp_get_max_threads() for lib in libs]
    for lib in libs:
        lib.omp_set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in zip(libs, before):
            lib.omp_set_num_threads(n)


def _csf(xyz: np.ndarray, resolution: float, rigidness: int, threshold: float, slope_smooth: bool,
         iterations: int, time_step: float):
    import CSF

    csf = CSF.CSF()
    csf.params.bSloopSmooth = bool(slope_smooth)
    csf.params.cloth_resolution = float(resolution)
    csf.params.rigidness = int(rigidness)
    csf.params.class_threshold = float(threshold)
    csf.params.interations = int(iterations)   # sic: the package's spelling
    csf.params.time_step = float(time_step)
    csf.setPointCloud(np.ascontiguousarray(xyz, dtype=np.float64))
    return csf


def csf_cloth(xyz: np.ndarray, *, resolution: float = 0.5, rigidness: int = 3, threshold: float = 0.5,
              slope_smooth: bool = False, iterations: int = 500, time_step: float = 0.65,
              detrend: bool = False) -> Cloth:
    """The CSF package's cloth for ``xyz`` ([N, 3], z up), slope post-processing included.

    ``detrend`` runs the package on the points minus their :func:`trend_plane` and adds the plane
    back to the cloth (bilinear interpolation reproduces a plane, so :meth:`Cloth.height_at` is the
    detrended cloth plus the plane at every point). The shear keeps every vertical distance, but the
    cloth starts nearer the terrain and settles sooner (on an 8 % slope 20-30 % less time)."""
    lo = R.bounds(xyz, 3)[0]
    pts = xyz - lo                                   # our own copy: detrended in place
    coef = None
    if detrend:
        coef = trend_plane(pts)
        pts[:, 2] -= _plane_at(coef, pts)
    csf = _csf(pts, resolution, rigidness, threshold, slope_smooth, iterations, time_step)
    del pts
    with _silenced_stdout(), one_cloth_thread():
        p = np.asarray(csf.do_cloth_export(), dtype=np.float64).reshape(-1, 3)
    if coef is not None:
        p[:, 2] += _plane_at(coef, p)
    cols = int(np.argmax(p[:, 1] != p[0, 1])) or len(p)   # particles come row by row, x fastest
    return Cloth(heights=p[:, 2].reshape(-1, cols) + lo[2], x0=float(p[0, 0] + lo[0]),
                 y0=float(p[0, 1] + lo[1]), step=float(resolution))


def trend_plane(xyz: np.ndarray, max_points: int = 200_000) -> np.ndarray:
    """Least-squares plane z = a x + b y + c through (at most ``max_points`` evenly strided) points:
    the tilt a cloth need not fall through."""
    p = xyz[::-(-len(xyz) // max_points)]
    A = np.column_stack([p[:, 0], p[:, 1], np.ones(len(p))])
    return np.linalg.lstsq(A, p[:, 2], rcond=None)[0]


def _plane_at(coef: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return coef[0] * xy[:, 0] + coef[1] * xy[:, 1] + coef[2]


def csf_ground(xyz: np.ndarray, *, resolution: float = 0.5, rigidness: int = 3, threshold: float = 0.5,
               slope_smooth: bool = False, iterations: int = 500, time_step: float = 0.65,
               detrend: bool = False, package_classification: bool = False) -> np.ndarray:
    """The CSF package on ``xyz`` ([N, 3], z up); a bool ground mask. Package defaults = its defaults.

    Points within ``threshold`` of the cloth (:func:`csf_cloth`, ``detrend`` included) are ground. That is
    the package's own rule; ``package_classification=True`` lets the package apply it (``do_filtering``,
    the reference: the same masks, but reading its index vectors back costs 0.3 us per point)."""
    kw = dict(resolution=resolution, rigidness=rigidness, threshold=threshold, slope_smooth=slope_smooth,
              iterations=iterations, time_step=time_step)
    if not package_classification:
        return np.abs(xyz[:, 2] - csf_cloth(xyz, detrend=detrend, **kw).height_at(xyz)) < threshold
    import CSF

    pts = xyz - R.bounds(xyz, 3)[0]
    if detrend:
        pts[:, 2] -= _plane_at(trend_plane(pts), pts)
    csf = _csf(pts, **kw)
    ground, other = CSF.VecInt(), CSF.VecInt()
    with _silenced_stdout(), one_cloth_thread():
        csf.do_filtering(ground, other, exportCloth=False)
    mask = np.zeros(len(xyz), dtype=bool)
    mask[np.fromiter(ground, dtype=np.int64, count=len(ground))] = True
    return mask


def fits_one_tile(extent: np.ndarray, tile_m: float, margin_m: float) -> bool:
    """Whether a cloud of this xy ``extent`` is one tile of :func:`cloth_tiles` (a tile and its margins)."""
    return bool(max(extent) <= tile_m + 2 * margin_m)


def cloth_tiles(xy: np.ndarray, tile_m: float = 250.0, margin_m: float = 10.0) -> list | None:
    """The tiles :func:`csf_tiled` runs: (indices, core mask) per tile; None when one tile covers all."""
    lo, hi = R.bounds(xy)
    if fits_one_tile(hi - lo, tile_m, margin_m):
        return None
    # buckets of margin size, so that a tile plus its margin is a block of whole buckets
    per = max(1, int(round(tile_m / margin_m)))
    bx = ((xy[:, 0] - lo[0]) / margin_m).astype(np.int64)      # >= 0: truncation is floor
    by = ((xy[:, 1] - lo[1]) / margin_m).astype(np.int64)
    nbx, nby = int(bx.max()) + 1, int(by.max()) + 1
    key = by * nbx + bx
    order = _stable_argsort(key, nbx * nby)
    start = np.searchsorted(key[order], np.arange(nbx * nby + 1))
    # the extent split into equal tiles of at most ``per`` buckets a side (not ``per`` from the corner and
    # a sliver at the far edge): tiles of one size keep the cloth workers evenly loaded
    px = -(-nbx // -(-nbx // per))
    py = -(-nby // -(-nby // per))
    tiles = []
    for ty in range(0, nby, py):
        for tx in range(0, nbx, px):
            rows = range(max(ty - 1, 0), min(ty + py + 1, nby))
            idx = np.concatenate([order[start[r * nbx + max(tx - 1, 0)]:start[r * nbx + min(tx + px + 1, nbx)]]
                                  for r in rows])
            ix, iy = bx[idx], by[idx]
            core = (ix >= tx) & (ix < tx + px) & (iy >= ty) & (iy < ty + py)
            if len(idx) >= 10 and core.any():
                tiles.append((idx, core))
    return tiles


def csf_tiled(xyz: np.ndarray, *, tile_m: float = 250.0, margin_m: float = 10.0, tiles: list | None = None,
              workers: int = 0, **csf_kw) -> np.ndarray:
    """:func:`csf_ground` on square tiles of ``tile_m`` with ``margin_m`` of overlap on each side; each
    point takes the class from the tile whose core holds it (``tiles``: :func:`cloth_tiles` of these
    points, when the caller runs the same points several times).

    The package's run time grows faster than its cloth (1 km2 at 1 m in one piece: 14 s; as 16 tiles
    of 250 m: 6 s). Tiles keep every run small; the margin keeps the cloth's free edges away from the
    cores. Each cloth runs on one OpenMP thread (:func:`one_cloth_thread`). ``workers`` 0 runs the tiles
    in this process; ``workers`` >= 1 on that many worker processes at once (the package holds the GIL).
    Both give the same classes, for any number of workers, on every machine (``tests/test_ground.py``).
    """
    return TiledCloth(xyz, tile_m=tile_m, margin_m=margin_m, tiles=tiles, workers=workers, **csf_kw).result()


class TiledCloth:
    """:func:`csf_tiled`, started: with ``workers`` >= 1 the first tiles are on their way to the worker
    processes when the constructor returns, and :meth:`result` collects the mask. In between, the
    caller's own work runs while the workers run the cloth (on two cores with one tile, the second core
    is otherwise idle). The mask is the same as :func:`csf_tiled`'s, whatever runs in between. The
    workers serve one started cloth at a time: starting another before this one's :meth:`result`
    abandons this one (its workers are restarted, and its :meth:`result` raises)."""

    def __init__(self, xyz: np.ndarray, *, tile_m: float = 250.0, margin_m: float = 10.0,
                 tiles: list | None = None, workers: int = 0, **csf_kw):
        if tiles is None:
            tiles = cloth_tiles(xyz[:, :2], tile_m, margin_m)
        self._whole = tiles is None     # one tile: the cloud itself, no copy and no margin to drop
        self._xyz, self._tiles, self._kw = xyz, tiles or [None], csf_kw
        self._workers = min(workers, len(self._tiles))
        # the largest tiles first, so that a large and a small tile seldom share a turn
        self._order = [0] if self._whole else sorted(range(len(tiles)), key=lambda i: -len(tiles[i][0]))
        self._pool = None
        self._mask = None
        if self._workers > 0:
            self._pool = _ClothWorkers.get(self._workers)
            self._pool.owner = self
            self._send(self._order[:self._workers])

    def _points(self, i: int) -> np.ndarray:
        return self._xyz if self._whole else self._xyz[self._tiles[i][0]]

    def _send(self, group: list) -> None:
        for k, i in enumerate(group):
            self._pool.send(k, self._points(i), self._kw)

    def result(self) -> np.ndarray:
        """The ground mask: each point's class from the tile whose core holds it."""
        if self._mask is not None:
            return self._mask
        tiles, n = self._tiles, self._workers
        if n <= 0:
            masks = [csf_ground(self._points(i), **self._kw) for i in range(len(tiles))]
        else:               # one tile per worker at a time
            if self._pool.owner is not self:
                raise RuntimeError("this cloth was abandoned: another cloth was started in this process "
                                   "before its result was collected (one started cloth at a time)")
            masks: list = [None] * len(tiles)
            for start in range(0, len(self._order), n):
                group = self._order[start:start + n]
                if start:
                    self._send(group)
                for k, i in enumerate(group):
                    masks[i] = self._pool.receive(k)
            self._pool.owner = None
        if self._whole:
            mask = masks[0]
        else:
            mask = np.zeros(len(self._xyz), dtype=bool)
            for (idx, core), tile_mask in zip(tiles, masks):
                mask[idx[core]] = tile_mask[core]
        self._mask = mask
        return mask


class _ClothWorkers:
    """Child processes that run :func:`csf_ground` on the tiles they are sent (``python -m
    gsrecon.geom._cloth_worker``: a tile and its keyword arguments in on stdin, its ground mask out
    on stdout). Started once per process and kept (a fresh interpreter takes about 0.2 s to import us).

    Not ``multiprocessing``: spawned children re-run the user's main script, and a forked child of a process
    whose OpenMP pool runs hangs in its first parallel region with more than one thread (libgomp is not
    fork-safe; forked workers hung in our test suite while the package still ran on torch's runtime
    unpinned). A fresh interpreter starts from a clean state whatever the parent ran."""

    _pool: "_ClothWorkers | None" = None

    def __init__(self):
        self.procs = []
        self.writers: dict = {}     # worker index -> the thread writing its tile
        self.pending: set = set()   # workers with a tile sent and its mask not read yet
        self.owner = None           # the TiledCloth whose tiles they are

    @classmethod
    def get(cls, n: int) -> "_ClothWorkers":
        if cls._pool is None:
            import atexit

            cls._pool = cls()
            atexit.register(cls._pool.close)
        pool = cls._pool
        for k in list(pool.pending):    # a tile sent and never collected (its caller failed, or started
            pool.procs[k].kill()        # another cloth first): that worker's next answer would be stale
            pool.procs[k].wait()
        for writer in pool.writers.values():    # their pipes are closed now: the writes end
            writer.join()
        pool.writers.clear()
        pool.pending.clear()
        pool.owner = None
        pool.procs = [p for p in pool.procs if p.poll() is None]
        while len(pool.procs) < n:
            pool.procs.append(pool._start())
        return pool

    @staticmethod
    def _start():
        import subprocess

        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "GSRECON_NUM_THREADS": "1",
               "PYTHONPATH": os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])}
        return subprocess.Popen([sys.executable, "-m", "gsrecon.geom._cloth_worker"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)

    def send(self, k: int, pts: np.ndarray, csf_kw: dict) -> None:
        """Sends a tile to worker ``k`` and returns at once: a thread writes it (the pipe holds 64 kB, so a
        write waits for the worker to read, and a worker still starting reads nothing for 0.3 s)."""
        import json
        import threading

        head = json.dumps({"n": len(pts), "kw": csf_kw}).encode()
        data = np.ascontiguousarray(pts, dtype=np.float64)
        proc = self.procs[k]

        def write():
            try:
                proc.stdin.write(len(head).to_bytes(8, "little") + head)
                proc.stdin.write(memoryview(data).cast("B"))
                proc.stdin.flush()
            except (OSError, ValueError):
                pass            # the worker died (receive() says so) or the pool closed at exit

        self.pending.add(k)
        self.writers[k] = threading.Thread(target=write, daemon=True)
        self.writers[k].start()

    def receive(self, k: int) -> np.ndarray:
        proc = self.procs[k]
        self.writers.pop(k).join()
        n = int.from_bytes(_read_exactly(proc.stdout, 8, proc), "little")
        mask = np.frombuffer(_read_exactly(proc.stdout, n, proc), dtype=np.uint8).astype(bool)
        self.pending.discard(k)
        return mask

    def close(self) -> None:
        for proc in self.procs:
            try:
                proc.stdin.close()
                proc.wait(timeout=10)
            except Exception:      # noqa: BLE001 - at exit: a worker that will not stop is killed
                proc.kill()
        self.procs = []


def _read_exactly(stream, n: int, proc=None) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            if proc is None:
                raise EOFError
            raise RuntimeError(f"cloth worker {proc.pid} exited with {proc.wait()} (see its message above)")
        buf += chunk
    return bytes(buf)


def _cloth_worker() -> int:
    """The loop of a cloth worker process (:class:`_ClothWorkers`). The package prints on the C-level
    stdout, so the results go out on a copy of it and stdout itself goes to /dev/null."""
    import json

    out = os.fdopen(os.dup(1), "wb")
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    stdin = sys.stdin.buffer
    while True:
        try:
            size = int.from_bytes(_read_exactly(stdin, 8), "little")
        except EOFError:
            return 0
        head = json.loads(_read_exactly(stdin, size))
        pts = np.frombuffer(_read_exactly(stdin, 24 * head["n"]), dtype=np.float64).reshape(-1, 3)
        mask = csf_ground(pts, **head["kw"]).astype(np.uint8).tobytes()
        out.write(len(mask).to_bytes(8, "little") + mask)
        out.flush()


# ---------------------------------------------------------------- parameter rule

def point_spacing(xyz: np.ndarray) -> float:
    """Mean point spacing sqrt(occupied area / points); the area is counted in cells twice the
    spacing of the bounding box, so that gaps (water, missing strips) do not count and cells of
    sparse clouds are not mostly empty."""
    lo, hi = R.bounds(xyz)
    ext = hi - lo
    cell = max(2.0 * float(np.sqrt(max(ext[0] * ext[1], 1e-6) / len(xyz))), 0.05)
    grid = RasterGrid.covering(lo[0], lo[1], hi[0], hi[1], cell)     # grid_for without a second bounds pass
    occupied = int((R.cell_count(grid, xyz[:, :2]) > 0).sum())
    return float(np.sqrt(occupied * cell ** 2 / len(xyz)))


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
        **_noise_rule(cfg, noise_m))


def _noise_rule(cfg: GroundConfig, noise_m: float) -> dict:
    return {"noise_m": float(noise_m),
            "class_threshold_m": cfg.class_threshold_m or max(0.5, 5 * noise_m),
            "height_tolerance_m": cfg.height_tolerance_m or max(0.3, 3 * noise_m)}


# ---------------------------------------------------------------- DTM

def dtm_from_ground(xyz: np.ndarray, ground: np.ndarray, grid: RasterGrid, mode: str = "smooth") -> np.ndarray:
    """A gap-free DTM on ``grid``: per-pixel median of the ground points, holes filled.

    ``mode="smooth"`` fills holes with a membrane interpolation (the DTM users get);
    ``mode="upper"`` with the higher of that and the nearest ground value (the re-test's surface).
    """
    return _fill(R.cell_median(grid, xyz[ground, :2], xyz[ground, 2]), mode)


def _fill(med: np.ndarray, mode: str) -> np.ndarray:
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
    return R.median3x3(_fill(cells.median(ground), "upper"))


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
            dtm = R.median3x3(_fill(new_med, "upper"))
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
        d = R.median3x3(_fill(crop, "upper"))
        out[r0:r1, c0:c1] = d[r0 - R0:r1 - R0, c0 - C0:c1 - C0]
        boxes.append((r0, r1, c0, c1))
    return out, boxes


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
    dtm = _fill(cells.median(ground), "smooth")
    g = np.flatnonzero(ground)
    g = g[::-(-len(g) // max_points)]        # residuals of at most a million points: a MAD that is 0.1 % sure
    d = xyz[g, 2] - R.sample_bilinear(dtm, grid, xyz[g, :2])
    return float(1.4826 * np.median(np.abs(d - np.median(d))))


# ---------------------------------------------------------------- the stage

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
        z = xyz[idx, 2]
        k = np.floor((z - z.min()) / bin_m).astype(np.int64)
        counts = np.bincount(k)
        dense = np.flatnonzero(counts >= max(1, min_fraction * len(idx)))
        if len(dense):
            ground[idx[k == dense[0]]] = True
    return ground


def _hisa_filter(xyz: np.ndarray, cfg: GroundConfig, keep: np.ndarray, low: np.ndarray, secs: dict,
                 spacing_m: float) -> GroundResult:
    t = time.perf_counter()
    params = choose_parameters(xyz[keep], cfg, spacing_m=spacing_m)
    secs["parameters"] = time.perf_counter() - t
    t = time.perf_counter()
    ground = np.zeros(len(xyz), dtype=bool)
    ground[np.flatnonzero(keep)] = hisa_ground(xyz[keep], cfg.hisa_bin_m, cfg.hisa_min_fraction, cfg.hisa_tile_m)
    secs["hisa"] = time.perf_counter() - t
    t = time.perf_counter()
    grid = R.grid_for(xyz, cfg.dtm_gsd_m, margin_cells=0)
    dtm = dtm_from_ground(xyz, ground, grid) if ground.any() else np.full((grid.height, grid.width), np.nan)
    secs["dtm"] = time.perf_counter() - t
    return GroundResult(ground=ground, low_noise=low, dtm=dtm, grid=grid, params=params, seconds=secs)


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
    return R.one_per_cell(R.grid_for(xyz, cell), xyz[:, :2], np.random.default_rng(0))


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


def ground_filter(xyz: np.ndarray, cfg: GroundConfig = GroundConfig()) -> GroundResult:
    """Classify ``xyz`` ([N, 3] metres, z up) into ground / other and interpolate the DTM.

    Everything but the spacing and the last classification works on the working subset
    (:func:`working_subset`), so the cost per point of a dense cloud is a few array passes."""
    from gsrecon.core.runtime import num_threads

    xyz = check_cloud("input", xyz, 10, "the ground filter")
    workers = num_threads()
    secs: dict[str, float] = {}
    t = time.perf_counter()
    if cfg.method == "csf":
        # the cloth workers boot (0.3 s: a fresh interpreter importing numpy and the package) while
        # this process reads the cloud; a cloud of one tile needs one
        lo, hi = R.bounds(xyz)
        _ClothWorkers.get(1 if fits_one_tile(hi - lo, cfg.tile_m, cfg.tile_margin_m) else workers)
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
        return _hisa_filter(xyz, cfg, ~low, low, secs, spacing)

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
        from scipy import ndimage          # 0.5 s to import, once per process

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
        params = dataclasses.replace(params, **_noise_rule(cfg, noise))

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
            trend = ndimage.uniform_filter(_fill(lcells.median(g), "smooth"), cfg.level_smooth_cells,
                                           mode="nearest")
            levelled = sub[:, 2] - lsample(trend)
        previous, g = g, test(cloth(levelled, params), params)
        changed.append(float((previous != g).mean()))

    t = time.perf_counter()
    ground = np.zeros(len(xyz), dtype=bool)
    below = np.zeros(len(xyz), dtype=bool)
    if not cfg.retest:
        ground[w] = g
    elif g.any():
        dtm = last_dtm if last_dtm is not None else retest_dtm(rcells, g)
        ground, below = classify_points(xyz, retest_bounds(dtm, rgrid.gsd_m, t0=params.height_tolerance_m, **tol),
                                        rgrid, ~low)
    secs["classify"] = time.perf_counter() - t

    with clock("dtm"):
        if ground.any():
            # from the working subset: one random point per half-cloth cell, as unbiased as all of them
            dtm = _fill(dcells.median(g), "smooth") if cfg.retest else dtm_from_ground(xyz, ground, grid)
            dtm[far] = np.nan
        else:
            dtm = np.full((grid.height, grid.width), np.nan)
    return GroundResult(ground=ground, low_noise=low | below, dtm=dtm, grid=grid, params=params, seconds=secs,
                        changed=changed)


def filter_errors(pred_ground: np.ndarray, ref_ground: np.ndarray) -> dict:
    """Sithole & Vosselman (2004): type I (ground rejected), type II (object accepted), total, kappa."""
    p = np.asarray(pred_ground, dtype=bool)
    r = np.asarray(ref_ground, dtype=bool)
    if p.shape != r.shape:
        raise InputDataError(f"classification lengths differ: {p.shape} vs {r.shape}")
    a = float(np.sum(r & p))     # ground kept
    b = float(np.sum(r & ~p))    # type I
    c = float(np.sum(~r & p))    # type II
    d = float(np.sum(~r & ~p))
    n = a + b + c + d
    po = (a + d) / n
    pe = ((a + b) * (a + c) + (c + d) * (b + d)) / n ** 2
    return {"type1": b / (a + b) if a + b else 0.0, "type2": c / (c + d) if c + d else 0.0,
            "total": (b + c) / n, "kappa": (po - pe) / (1 - pe) if pe < 1 else 1.0, "points": int(n)}


def write_ground(out_dir, cloud, result: GroundResult, *, source: str = "", config: GroundConfig | None = None) -> dict:
    """``ground.las`` (every input point, input order, class 2/1), ``dtm.tif``, ``report.json``/``.md``."""
    import pathlib

    from gsrecon.core.config import to_dict
    from gsrecon.core.io import write_json, write_text
    from gsrecon.core.io.clouds import PointCloud, write_las
    from gsrecon.core.io.rasters import write_geotiff

    out = pathlib.Path(out_dir)
    fields = {k: v for k, v in cloud.fields.items() if k != "classification"}
    fields["classification"] = result.classification
    write_las(out / "ground.las", PointCloud(cloud.xyz, fields))
    write_geotiff(out / "dtm.tif", result.dtm.astype(np.float32), result.grid, nodata=float("nan"))
    report = {"source": source, **result.summary(), "config": to_dict(config) if config else None,
              "outputs": {"cloud": "ground.las", "dtm": "dtm.tif"}}
    write_json(out / "report.json", report)
    p = result.params
    lines = ["# Ground filter report", "", f"source: `{source}`", "",
             "| | |", "|---|---|",
             f"| points | {report['points']} |", f"| ground | {report['ground']} ({100 * report['ground_share']:.1f} %) |",
             f"| other | {report['other']} (of which low noise {report['low_noise']}) |",
             f"| point spacing | {p.spacing_m:.2f} m |", f"| terrain slope p90 | {p.slope_p90:.2f} |",
             f"| ground noise (robust sigma) | {p.noise_m:.3f} m |",
             f"| cloth resolution / rigidness / class threshold | {p.cloth_resolution_m:.2f} m / {p.rigidness} / "
             f"{p.class_threshold_m:.2f} m |",
             f"| re-test cell / height tolerance | {p.retest_cell_m:.2f} m / {p.height_tolerance_m:.2f} m |",
             f"| points re-classified per step (re-tested cloth, then each levelling pass) | "
             f"{', '.join(f'{100 * c:.2f} %' for c in result.changed) or '-'} |",
             f"| DTM | {result.grid.width} x {result.grid.height} px at {result.grid.gsd_m} m, "
             f"{report['dtm']['valid_pixels']} valid |",
             f"| time | {sum(result.seconds.values()):.1f} s |", ""]
    write_text(out / "report.md", "\n".join(lines))
    return report

