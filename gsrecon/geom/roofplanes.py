"""Roof planes of one building's points: region growing on k-NN normals (:func:`grow_roof_planes`), and
sequential RANSAC (:func:`extract_roof_planes`, seeded) with the same normals' agreement and DBSCAN splitting
of each plane's inliers into connected patches, least-squares refit, walls and small patches dropped.

The plane extraction of gaussian-splatting-buildings-cfd §2.3 (RANSAC, then DBSCAN with point density to
keep real planes). The LoD2.2 solids are built over these planes' partition of the footprint
(:mod:`gsrecon.geom.roofs`, :mod:`gsrecon.geom.lod22`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import NamedTuple

import numpy as np

from gsrecon.core.cluster import dbscan
from gsrecon.core.errors import InputDataError, check_cloud
from gsrecon.geom.raster import point_spacing


@dataclasses.dataclass(frozen=True)
class RoofPlaneConfig:
    distance_m: float = 0.15        # plane tolerance (RANSAC inliers, region growth) ...
    noise_factor: float = 2.5       # ... at least this many times the range noise measured on the buildings'
                                    # points, where the crowns are out first (the buildings stage,
                                    # resolve_plane_distance); 0: distance_m alone
    noise_m: float | None = None    # the cloud's noise (m, one sigma); None: read from its points by the
                                    # buildings stage (range_noise)
    iterations: int = 500
    min_points: int = 15            # a patch below this is not a plane (callers filter by area too) ...
    min_plane_m2: float | None = None   # ... > 0: in a sparser building, one holding the points of this much
                                    # roof (plan, at its spacing) is, down to MIN_POINTS_FLOOR (plane_min_points);
                                    # None (auto): MASKED_MIN_PLANE_M2 where the crowns are taken out first
                                    # (a tree mask or the cloud's classes), else 0, off (the buildings stage's
                                    # choice: unmasked crowns would make planes too)
    max_slope_deg: float = 78.0     # steeper planes are walls (mansard faces reach 70)
    eps_m: float | None = None      # DBSCAN radius splitting a plane's inliers; None = 2.5 x spacing
    normal_deg: float = 20.0        # inliers whose own (k-NN) normal differs more than this are not the plane's
    normal_neighbors: int = 12      # points whose covariance gives a point's own normal (knn_normals)
    normal_choices: int = 1         # 1: each point's own normal (normal_neighbors); > 1: the flattest of the
                                    # neighbourhoods of choice_neighbors points around its this many nearest
                                    # (itself included) that pass within distance_m of it (knn_normals): better
                                    # roofs, slower on large ones (docs/buildings.md, "Chosen normals")
    choice_neighbors: int = 20
    max_planes: int = 30
    max_misses: int = 10            # consecutive RANSAC planes yielding no roof patch before stopping
    seed: int = 0

    def __post_init__(self):
        if not (self.distance_m > 0 and self.min_points >= 3 and 0 < self.max_slope_deg < 90):
            raise InputDataError("roofplanes: distance_m > 0, min_points >= 3 and 0 < max_slope_deg < 90 needed")
        if not self.noise_factor >= 0:
            raise InputDataError(f"roofplanes.noise_factor must be >= 0, got {self.noise_factor}")
        if self.noise_m is not None and not self.noise_m >= 0:
            raise InputDataError(f"roofplanes.noise_m must be >= 0, got {self.noise_m}")
        if self.min_plane_m2 is not None and self.min_plane_m2 < 0:
            raise InputDataError(f"roofplanes.min_plane_m2 must be >= 0, got {self.min_plane_m2}")
        if self.normal_neighbors < 3 or self.choice_neighbors < 3:
            raise InputDataError("roofplanes.normal_neighbors and choice_neighbors must be >= 3, got "
                                 f"{self.normal_neighbors} and {self.choice_neighbors}")
        if self.normal_choices < 1:
            raise InputDataError(f"roofplanes.normal_choices must be >= 1, got {self.normal_choices}")


MIN_POINTS_FLOOR = 8     # a plane through 10 cm of noise needs some points, whatever the density
MASKED_MIN_PLANE_M2 = 1.25   # min_plane_m2 (auto) where a tree mask or the cloud's classes took the crowns out


def plane_min_points(cfg: RoofPlaneConfig, spacing_m: float) -> int:
    """The fewest points that make a plane in a building of point spacing ``spacing_m``: those of
    ``min_plane_m2`` of roof, at most ``min_points`` and at least :data:`MIN_POINTS_FLOOR` (or
    ``min_points`` where that is lower); ``min_plane_m2`` 0 or None: ``min_points``. A count fixed
    for every cloud asks a sparse or thinned-out building for more roof than a dense one: 15 points are
    1.25 m² at a spacing of 0.29 m, 1.8 m² at 0.35 m (the synthetic lidar with 30 % of its building points
    dropped), where ``min_plane_m2: 1.25`` asks for 11. With a tree mask or the cloud's classes that
    recovers small faces; without either, the crowns that pass the point rule make more planes too, so the
    buildings stage asks for it (:data:`MASKED_MIN_PLANE_M2`) only where the crowns are out first
    (`docs/buildings.md`)."""
    if not cfg.min_plane_m2 or not spacing_m > 0:
        return cfg.min_points
    need = math.ceil(cfg.min_plane_m2 / spacing_m ** 2 - 1e-9)
    return min(cfg.min_points, max(min(MIN_POINTS_FLOOR, cfg.min_points), need))


NOISE_NEIGHBORS = 12      # points in each neighbourhood of range_noise
NOISE_QUANTILE = 0.25     # of their residuals: the lower part, on single faces (ridges and crowns sit higher)
NOISE_QUERIES = 100_000   # neighbourhoods range_noise looks at, at most (evenly spread over the points)


def range_noise(xyz: np.ndarray, k: int = NOISE_NEIGHBORS) -> float:
    """The noise (m, one sigma, across the surface) of a cloud of roofs: each point's RMS distance to the
    least-squares plane z = ax + by + c through its ``k`` nearest points in xy (itself included), taken at the
    :data:`NOISE_QUANTILE` and divided by what that quantile is for Gaussian noise on a plane,
    sqrt(chi2(q, k - 3) / k). A neighbourhood on one face sees the sensor's noise; one across a ridge, an
    edge or a crown sees more, hence the lower quantile. The neighbours are taken in xy, not in 3D, so
    that noise as large as the point spacing does not choose its own neighbours (3D neighbours, or the
    smallest eigenvalue of their covariance, read 10 cm of noise at 10 cm spacing as about 7 cm; this way,
    9 cm). 0.0 for fewer
    than ``k`` points or neighbourhoods; at most :data:`NOISE_QUERIES` neighbourhoods, every point a
    neighbour."""
    from scipy.spatial import cKDTree
    from scipy.stats import chi2

    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) < k:
        return 0.0
    local = xyz - xyz.mean(axis=0)
    query = local[:: max(1, math.ceil(len(local) / NOISE_QUERIES)), :2]
    _, nn = cKDTree(local[:, :2]).query(query, k=k)
    nb = local[nn] - local[nn].mean(axis=1, keepdims=True)          # [N, k, 3], centred
    a = nb[:, :, :2]
    ata = np.einsum("nki,nkj->nij", a, a)
    atz = np.einsum("nki,nk->ni", a, nb[:, :, 2])
    det = ata[:, 0, 0] * ata[:, 1, 1] - ata[:, 0, 1] ** 2
    ok = det > 1e-12 * np.maximum(ata[:, 0, 0] + ata[:, 1, 1], 1e-12) ** 2    # not collinear in xy
    if not ok.any():
        return 0.0
    slope = np.linalg.solve(ata[ok], atz[ok][:, :, None])[:, :, 0]
    res = nb[ok, :, 2] - np.einsum("nki,ni->nk", a[ok], slope)
    rms = np.sqrt(np.mean(res ** 2, axis=1) / (1.0 + np.sum(slope ** 2, axis=1)))    # across the plane
    return float(np.quantile(rms, NOISE_QUANTILE) / math.sqrt(chi2.ppf(NOISE_QUANTILE, k - 3) / k))


def plane_distance(cfg: RoofPlaneConfig, noise_m: float) -> float:
    """The plane tolerance for a cloud of height noise ``noise_m``: ``distance_m``, or ``noise_factor``
    times the noise where that is more (2.5 sigma holds 98.8 % of a plane's points)."""
    return max(cfg.distance_m, cfg.noise_factor * noise_m)


@dataclasses.dataclass
class RoofPlane:
    normal: np.ndarray      # unit, pointing up
    d: float                # n . x + d = 0
    index: np.ndarray       # into the building's points
    rmse_m: float

    @property
    def slope_deg(self) -> float:
        return math.degrees(math.acos(min(1.0, abs(float(self.normal[2])))))


class KnnNormals(NamedTuple):
    normals: np.ndarray      # [N, 3] unit, z >= 0
    curvature: np.ndarray    # [N] smallest eigenvalue over their sum (0: flat)
    tree: object             # the points' cKDTree


def knn_normals(xyz: np.ndarray, k: int, choices: int = 1, distance: float = 0.0) -> KnnNormals:
    """Each point's normal and curvature from the covariance of its ``k`` nearest points (itself
    included): the eigenvector of the smallest eigenvalue, turned up.

    With ``choices`` > 1, each point takes instead the normal of the flattest (least curvature) of the
    neighbourhoods of its ``choices`` nearest points (itself first) whose plane, through their centroid,
    passes within ``distance`` of it; its own always counts. A point beside a ridge or a step, whose own
    neighbourhood straddles both sides, takes that of a point further into its face, so the neighbourhoods
    can be larger (less noise in the normals) without blurring the edges. A face of fewer than ``k`` points
    standing apart (a dormer's, 2 m above its roof) loses its normals: every neighbourhood reaches the roof
    below. ``curvature`` stays each point's own (where the flattest points are, :func:`grow_roof_planes`
    seeds)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    _, nn = tree.query(xyz, k=min(k, len(xyz)))
    nn = nn.reshape(len(xyz), -1)
    centroid = xyz[nn].mean(axis=1)
    nb = xyz[nn] - centroid[:, None]
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    normals = v[:, :, 0] * np.sign(v[:, 2:3, 0] + 1e-12)
    curvature = w[:, 0] / np.maximum(w.sum(axis=1), 1e-12)
    if choices <= 1:
        return KnnNormals(normals, curvature, tree)
    cand = nn[:, :choices]                                                       # [N, c], itself first
    off = np.abs(np.einsum("nci,nci->nc", normals[cand], xyz[:, None, :] - centroid[cand]))
    score = np.where(off <= distance, curvature[cand], np.inf)
    score[:, 0] = curvature[cand[:, 0]]                         # its own (itself, the nearest) always counts
    return KnnNormals(normals[cand[np.arange(len(xyz)), np.argmin(score, axis=1)]], curvature, tree)


def knn_normals_reference(xyz: np.ndarray, k: int, choices: int, distance: float) -> np.ndarray:
    """:func:`knn_normals`' chosen normals point by point (the reference it is tested against)."""
    from scipy.spatial import cKDTree

    _, nn = cKDTree(xyz).query(xyz, k=min(k, len(xyz)))
    nn = nn.reshape(len(xyz), -1)
    fits = []
    for i in range(len(xyz)):
        pts = xyz[nn[i]]
        c = pts.mean(axis=0)
        w, v = np.linalg.eigh((pts - c).T @ (pts - c))
        fits.append((v[:, 0] * np.sign(v[2, 0] + 1e-12), c, w[0] / max(w.sum(), 1e-12)))
    out = np.empty_like(xyz)
    for i in range(len(xyz)):
        best, _, best_c = fits[nn[i, 0]]
        for j in nn[i, 1:choices]:
            n, c, curv = fits[j]
            if abs(float(n @ (xyz[i] - c))) <= distance and curv < best_c:
                best, best_c = n, curv
        out[i] = best
    return out


def roof_normals(xyz: np.ndarray, cfg: RoofPlaneConfig) -> KnnNormals:
    """:func:`knn_normals` as ``cfg`` asks: each point's own of ``normal_neighbors`` points, or, with
    ``normal_choices`` > 1, the flattest of the neighbourhoods of ``choice_neighbors`` points around its
    ``normal_choices`` nearest that pass within ``distance_m`` of it."""
    if cfg.normal_choices <= 1:
        return knn_normals(xyz, cfg.normal_neighbors)
    return knn_normals(xyz, cfg.choice_neighbors, cfg.normal_choices, cfg.distance_m)


def fit_plane(xyz: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane (normal up, d, RMSE) through ``xyz``."""
    c = xyz.mean(axis=0)
    _, _, vt = np.linalg.svd(xyz - c, full_matrices=False)
    n = vt[-1]
    if n[2] < 0:
        n = -n
    d = -float(n @ c)
    return n, d, float(np.sqrt(np.mean((xyz @ n + d) ** 2)))


def ransac_plane(xyz: np.ndarray, distance: float, iterations: int, rng: np.random.Generator
                 ) -> tuple[np.ndarray, float, np.ndarray]:
    """The plane with the most points within ``distance`` among ``iterations`` random 3-point samples,
    refitted to its inliers: (unit normal, d, inlier indices). Seeded and single-threaded, so the same
    points give the same plane every time (Open3D's parallel ``segment_plane``, seeded, did not: one of
    four identical runs of a town's buildings came out with another roof)."""
    n = len(xyz)
    s = rng.integers(0, n, size=(iterations, 3))
    a = xyz[s[:, 0]]
    normal = np.cross(xyz[s[:, 1]] - a, xyz[s[:, 2]] - a)
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12
    normal[ok] /= length[ok, None]
    d = -np.einsum("ij,ij->i", normal, a)
    chunk = max(1, min(128, 4_000_000 // max(n, 1)))
    best, best_count = -1, -1
    for k in range(0, iterations, chunk):
        count = (np.abs(xyz @ normal[k:k + chunk].T + d[k:k + chunk]) <= distance).sum(axis=0)
        count[~ok[k:k + chunk]] = -1
        j = int(np.argmax(count))
        if count[j] > best_count:
            best, best_count = k + j, int(count[j])
    nb, db = normal[best], float(d[best])
    inl = np.flatnonzero(np.abs(xyz @ nb + db) <= distance)
    if len(inl) >= 3:                 # one least-squares refit on the inliers
        n2, d2, _ = fit_plane(xyz[inl])
        inl2 = np.flatnonzero(np.abs(xyz @ n2 + d2) <= distance)
        if len(inl2) >= len(inl):
            nb, db, inl = n2, d2, inl2
    return nb, db, inl


def extract_roof_planes(xyz: np.ndarray, cfg: RoofPlaneConfig = RoofPlaneConfig(),
                        spacing_m: float | None = None) -> list[RoofPlane]:
    """Planes of a building's points, largest first."""
    xyz = check_cloud("building", xyz, 3, "plane extraction")
    if spacing_m is None:
        spacing_m = point_spacing(xyz)
    eps = cfg.eps_m or 2.5 * spacing_m
    min_points = plane_min_points(cfg, spacing_m)
    rng = np.random.default_rng(cfg.seed)
    origin = xyz.mean(axis=0)
    local = xyz - origin
    point_normals = roof_normals(local, cfg).normals
    cos_normal = math.cos(math.radians(cfg.normal_deg))
    remaining = np.arange(len(xyz))
    planes: list[RoofPlane] = []
    cos_max = math.cos(math.radians(cfg.max_slope_deg))
    misses = 0
    while len(remaining) >= min_points and len(planes) < cfg.max_planes and misses < cfg.max_misses:
        normal, _, inl = ransac_plane(local[remaining], cfg.distance_m, cfg.iterations, rng)
        inl = remaining[inl]
        if len(inl) < min_points:
            break
        consumed = inl
        agree = np.abs(point_normals[inl] @ normal) >= cos_normal
        inl = inl[agree]
        took = False
        labels = (dbscan(local[inl, :2], eps, 3) if len(inl) >= min_points
                  else np.zeros(0, dtype=np.int64))
        for lab in np.unique(labels[labels >= 0]):
            idx = inl[labels == lab]
            if len(idx) < min_points:
                continue
            n, d, rmse = fit_plane(local[idx])
            if n[2] < cos_max:
                continue   # a wall
            planes.append(RoofPlane(n, d - float(n @ origin), idx, rmse))
            took = True
        misses = 0 if took else misses + 1
        # the plane's normal-consistent inliers leave; the others go back unless nothing was taken
        remaining = np.setdiff1d(remaining, inl if took else consumed, assume_unique=True)
    planes.sort(key=lambda p: -len(p.index))
    return planes


def grow_roof_planes(xyz: np.ndarray, cfg: RoofPlaneConfig = RoofPlaneConfig(),
                     spacing_m: float | None = None) -> list[RoofPlane]:
    """Planes by region growing: seeds in order of flatness (k-NN PCA curvature); a neighbour joins
    when its own normal is within ``normal_deg`` of the region's plane and it lies within
    ``distance_m`` of it; the plane is refitted as the region grows. Faces steeper than
    ``max_slope_deg`` and regions under ``min_points`` are dropped."""
    xyz = check_cloud("building", xyz, 3, "plane extraction")
    if spacing_m is None:
        spacing_m = point_spacing(xyz)
    min_points = plane_min_points(cfg, spacing_m)
    origin = xyz.mean(axis=0)
    local = xyz - origin
    knn = roof_normals(local, cfg)
    normals, curvature = knn.normals, knn.curvature
    radius = 2.5 * spacing_m
    neigh = knn.tree.query_ball_point(local, r=radius)
    growth = _Growth(local, normals, neigh, math.cos(math.radians(cfg.normal_deg)), cfg.distance_m)
    cos_max = math.cos(math.radians(cfg.max_slope_deg))
    label = np.full(len(xyz), -1, dtype=np.int64)
    planes: list[RoofPlane] = []
    for seed in np.argsort(curvature, kind="stable"):
        if label[seed] >= 0 or abs(normals[seed, 2]) < cos_max:
            continue
        idx = growth.grow(int(seed), label)
        if len(idx) >= min_points:
            n, d, rmse = fit_plane(local[idx])
            if n[2] >= cos_max:
                label[idx] = len(planes)
                planes.append(RoofPlane(n, d - float(n @ origin), idx, rmse))
                continue
        label[idx] = -1      # a failed region: its points may still join a later one
        label[seed] = -3     # but not be a seed again
    # what growing could not take (steep narrow faces whose k-NN normals mix with their neighbours'):
    # sequential RANSAC on the leftover points
    left = np.flatnonzero(label < 0)
    if len(left) >= min_points:
        for p in extract_roof_planes(xyz[left], cfg, spacing_m=spacing_m):
            planes.append(RoofPlane(p.normal, p.d, left[p.index], p.rmse_m))
    planes.sort(key=lambda p: -len(p.index))
    return planes


class _Growth:
    """Region growing over one building's points: their local coordinates and k-NN normals, each point's
    neighbours (a k-d tree's ball query, one list per point) and the two thresholds of
    :func:`grow_roof_planes`. :meth:`grow` is the fast path, :meth:`grow_reference` the point-by-point
    reference it is tested against; both take a point when :meth:`agree` says so."""

    def __init__(self, local: np.ndarray, normals: np.ndarray, neigh: list, cos_n: float, distance: float):
        self.local, self.normals, self.neigh = local, normals, neigh
        self.local_l, self.normals_l = local.tolist(), normals.tolist()
        self.cos_n, self.distance = cos_n, distance
        lengths = np.fromiter(map(len, neigh), dtype=np.int64, count=len(neigh))
        self.start = np.concatenate([[0], np.cumsum(lengths)])
        self.flat = np.fromiter(itertools.chain.from_iterable(neigh), dtype=np.int64, count=int(self.start[-1]))

    def agree(self, j, n, c):
        """Whether point(s) ``j`` (an index or an index array) join a region of plane normal ``n`` through
        ``c``: their own normal within ``cos_n`` of it and their distance to it within ``distance``. The sums
        are written out, as :meth:`_ring` writes them in Python floats: both give the same bits."""
        nm, lc = self.normals[j].T, self.local[j].T
        dot = nm[0] * n[0] + nm[1] * n[1] + nm[2] * n[2]
        off = (lc[0] - c[0]) * n[0] + (lc[1] - c[1]) * n[1] + (lc[2] - c[2]) * n[2]
        return (abs(dot) >= self.cos_n) & (abs(off) <= self.distance)

    def _ring(self, frontier: list, label: np.ndarray, n, c) -> list:
        """The points joining from one ring, point by point (a small ring: Python beats numpy's call costs)."""
        nxt = []
        n0, n1, n2 = n
        c0, c1, c2 = c
        cos_n, distance, normals, local, neigh = self.cos_n, self.distance, self.normals_l, self.local_l, self.neigh
        for i in frontier:
            for j in neigh[i]:
                if label[j] != -1:
                    continue
                a0, a1, a2 = normals[j]
                if abs(a0 * n0 + a1 * n1 + a2 * n2) < cos_n:          # agree(j, n, c), written out
                    continue
                p0, p1, p2 = local[j]
                if abs((p0 - c0) * n0 + (p1 - c1) * n1 + (p2 - c2) * n2) <= distance:
                    label[j] = -2
                    nxt.append(j)
        return nxt

    def _ring_at_once(self, frontier: list, label: np.ndarray, n, c) -> list:
        """:meth:`_ring` for a large ring, as arrays: its points' neighbours list after list, the free ones
        that agree, each at its first appearance."""
        nodes = np.asarray(frontier, dtype=np.int64)
        lo, hi = self.start[nodes], self.start[nodes + 1]
        sizes = hi - lo
        offset = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        cand = self.flat[np.repeat(lo, sizes) + offset]
        cand = cand[label[cand] == -1]
        cand = cand[self.agree(cand, n, c)]
        _, first = np.unique(cand, return_index=True)
        nxt = cand[np.sort(first)]
        label[nxt] = -2
        return nxt.tolist()

    def grow(self, seed: int, label: np.ndarray, ring_at_once: int = 32) -> np.ndarray:
        """One region grown from ``seed`` over the free points (``label`` -1, marked -2 as they join), ring by
        ring: each ring's free neighbours that agree with the region's plane join in the order of their first
        appearance (a ring of ``ring_at_once`` points or more as arrays), then the plane is refitted when the
        region has doubled (from 10 points). The points of :meth:`grow_reference`, in its order."""
        region = [seed]
        label[seed] = -2
        n, c = self.normals_l[seed], self.local_l[seed]
        frontier = [seed]
        refit_at = 10
        while frontier:
            ring = self._ring_at_once if len(frontier) >= ring_at_once else self._ring
            frontier = ring(frontier, label, n, c)
            region += frontier
            if len(region) >= refit_at:
                pts = self.local[region]
                n = fit_plane(pts)[0].tolist()
                c = pts.mean(axis=0).tolist()
                refit_at = 2 * len(region)
        return np.asarray(region, dtype=np.int64)

    def grow_reference(self, seed: int, label: np.ndarray) -> np.ndarray:
        """:meth:`grow` point by point, in numpy scalars: each neighbour of each frontier point in turn."""
        region = [seed]
        label[seed] = -2
        n, c = self.normals[seed].copy(), self.local[seed].copy()
        frontier = [seed]
        refit_at = 10
        while frontier:
            nxt = []
            for i in frontier:
                for j in self.neigh[i]:
                    if label[j] == -1 and self.agree(np.int64(j), n, c):
                        label[j] = -2
                        region.append(j)
                        nxt.append(j)
            frontier = nxt
            if len(region) >= refit_at:
                n, _, _ = fit_plane(self.local[region])
                c = self.local[region].mean(axis=0)
                refit_at = 2 * len(region)
        return np.asarray(region, dtype=np.int64)
