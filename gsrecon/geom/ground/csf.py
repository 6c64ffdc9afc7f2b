"""The CSF package (Zhang et al. 2016) on one cloud: its cloth as a height field, its ground mask, and the
OpenMP pinning that makes it the same on every machine."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys

import numpy as np

from gsrecon.geom import raster as R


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
    global scope, and torch loads its own libgomp there (``RTLD_GLOBAL``). With torch imported ahead of the
    first cloth, the package runs on torch's runtime and its thread count (``LD_DEBUG=bindings`` shows it),
    so the pin must reach that runtime too."""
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
