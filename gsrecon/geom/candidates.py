"""From a classified cloud to building candidates: noise (HISA + SOR), vegetation (VDVI on colours,
tree mask from the orthophoto), height above the DTM, DBSCAN clusters with footprints.

Papers: uav-orthophoto-pointcloud-buildings §2.2–2.3 (tree mask, height filter, DBSCAN, hull) and
gaussian-splatting-buildings-cfd §2.3 (HISA, the VDVI variants). Every cluster yields a
:class:`Candidate` — accepted, or with a ``status`` saying why not; none silently disappears.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.frames import RasterGrid
from gsrecon.geom import raster as R
from gsrecon.geom.raster import point_spacing

# ---------------------------------------------------------------- noise

@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    bin_m: float = 3.0             # HISA interval
    min_fraction: float = 0.0005   # a tail interval with fewer than this share of the points is noise
    sor_neighbors: int = 16        # statistical outlier removal; sor_std_ratio 0 disables it
    sor_std_ratio: float = 3.0

    def __post_init__(self):
        if not self.bin_m > 0:
            raise InputDataError(f"noise.bin_m must be positive, got {self.bin_m}")
        if not 0 <= self.min_fraction < 1:
            raise InputDataError(f"noise.min_fraction must be in [0, 1), got {self.min_fraction}")


def hisa_outliers(z: np.ndarray, bin_m: float = 3.0, min_fraction: float = 0.0005) -> np.ndarray:
    """Points in the sparse *tail* intervals: walking down from the top and up from the bottom, every
    interval with fewer than ``min_fraction`` of the points is noise, until the first dense one.

    The paper's fixed 15 000 points becomes a share of the cloud. Only the tails are cut: a sparse
    interval between dense ones is the top of a tall building, not a cloud of noise.
    """
    if len(z) == 0:
        return np.zeros(0, dtype=bool)
    idx, counts = R.height_bins(z, bin_m)
    sparse = counts < max(1.0, min_fraction * len(z))
    n = len(counts)
    lo = 0
    while lo < n and sparse[lo]:
        lo += 1
    hi = n - 1
    while hi >= lo and sparse[hi]:
        hi -= 1
    return (idx < lo) | (idx > hi)


def statistical_outliers(xyz: np.ndarray, neighbors: int = 16, std_ratio: float = 3.0) -> np.ndarray:
    """Open3D's statistical outlier removal as a mask (True = outlier)."""
    out = np.zeros(len(xyz), dtype=bool)
    if std_ratio <= 0 or len(xyz) <= neighbors:
        return out
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(xyz - xyz.min(axis=0))))
    _, keep = pcd.remove_statistical_outlier(neighbors, std_ratio)
    out[:] = True
    out[np.asarray(keep, dtype=np.int64)] = False
    return out


# ---------------------------------------------------------------- vegetation

def vdvi(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """The visible-band difference vegetation index and its blue and red variants (eqs. 11–13):
    ``green`` = (2G − (R+B)) / (2G + R + B), likewise ``blue`` and ``red``; 0 where the sum is 0."""
    c = np.asarray(rgb, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InputDataError(f"colours must be [N, 3], got {list(c.shape)}")
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    s = r + g + b
    out = {}
    for name, main in (("green", g), ("blue", b), ("red", r)):
        den = main + s
        out[name] = np.where(den > 0, (3 * main - s) / np.where(den > 0, den, 1), 0.0)
    return out


def on_mask(xy: np.ndarray, mask: np.ndarray, grid: RasterGrid) -> np.ndarray:
    """True where a point falls on a non-zero pixel of ``mask`` (points off the raster: False).

    This is the paper's eq. 1 in the package's raster convention (row 0 at the top edge ``y0``)."""
    if mask.shape[:2] != (grid.height, grid.width):
        raise InputDataError(f"mask {mask.shape[:2]} does not match its grid {grid.height}x{grid.width}")
    if mask.ndim == 3:                  # an RGB(A) rendering of a mask: any non-zero channel
        mask = mask.max(axis=2)
    col, row, inside = grid.world_to_index(xy[:, 0], xy[:, 1])
    hit = np.zeros(len(xy), dtype=bool)
    hit[inside] = mask[row[inside], col[inside]] > 0
    return hit


# ---------------------------------------------------------------- candidates

@dataclasses.dataclass(frozen=True)
class CandidateConfig:
    min_height_m: float = 2.5        # above the DTM
    eps_m: float | None = None       # DBSCAN radius in xy; None = 2.5 x point spacing
    min_samples: int = 5
    min_points: int = 50             # clusters below these are kept as records with a status
    min_area_m2: float = 10.0
    hull_ratio: float = 0.3          # shapely concave_hull ratio (1 = convex hull), when hull_edge_spacings is 0
    hull_edge_spacings: float = 4.0  # concave hull: no edge longer than this many point spacings (a courtyard
                                     # or the gap between two wings wider than that stays open)
    shadow_deg: float = 30.0         # clusters joined across a gap no point of the cloud lies in, up to the
                                     # radius + their height apart x tan(this) wide: the lower roof in a
                                     # wall's shadow (_join_shadowed; 0: off)
    shadow_min_pairs: int = 4        # ... where at least this many of one's border points face the other so

    def __post_init__(self):
        if self.eps_m is not None and not self.eps_m > 0:
            raise InputDataError(f"candidates.eps_m must be positive, got {self.eps_m}")
        if not 0 < self.hull_ratio <= 1:
            raise InputDataError(f"candidates.hull_ratio must be in (0, 1], got {self.hull_ratio}")
        if self.hull_edge_spacings < 0:
            raise InputDataError(f"candidates.hull_edge_spacings must be >= 0, got {self.hull_edge_spacings}")
        if not 0 <= self.shadow_deg < 90 or self.shadow_min_pairs < 1:
            raise InputDataError(f"candidates.shadow_deg must be in [0, 90) and shadow_min_pairs >= 1, got "
                                 f"{self.shadow_deg} and {self.shadow_min_pairs}")


@dataclasses.dataclass
class Candidate:
    id: str
    index: np.ndarray            # into the input cloud
    footprint: object            # shapely Polygon (None when the cluster has no area)
    status: str                  # "ok" or why not
    height_m: float              # 95th percentile height above the DTM

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def cluster_candidates(xyz: np.ndarray, height: np.ndarray, cfg: CandidateConfig = CandidateConfig(),
                       spacing_m: float | None = None) -> list[Candidate]:
    """DBSCAN (scikit-learn) in xy of the points at least ``min_height_m`` above the DTM."""
    from sklearn.cluster import DBSCAN

    if len(xyz) != len(height):
        raise InputDataError(f"{len(xyz)} points but {len(height)} heights")
    tall = np.flatnonzero(height >= cfg.min_height_m)
    if len(tall) == 0:
        return []
    if cfg.eps_m is None or cfg.hull_edge_spacings:
        spacing_m = spacing_m or point_spacing(xyz[tall])
    eps = cfg.eps_m or 2.5 * spacing_m
    labels = DBSCAN(eps=eps, min_samples=cfg.min_samples).fit_predict(xyz[tall, :2] - xyz[tall, :2].min(axis=0))
    labels = _join_shadowed(xyz, tall, labels, eps, math.tan(math.radians(cfg.shadow_deg)), cfg.shadow_min_pairs,
                            cfg.min_points, cfg.min_area_m2)
    out = []
    order = np.argsort(labels, kind="stable")
    ls = labels[order]
    starts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]])
    for k, s in enumerate(starts):
        lab = ls[s]
        if lab < 0:
            continue
        e = starts[k + 1] if k + 1 < len(starts) else len(ls)
        idx = np.sort(tall[order[s:e]])
        hull = _hull(xyz[idx, :2], cfg, spacing_m)
        poly = hull if hull.geom_type == "Polygon" else None
        area = poly.area if poly is not None else 0.0
        if len(idx) < cfg.min_points:
            status = f"too few points ({len(idx)} < {cfg.min_points})"
        elif area < cfg.min_area_m2:
            status = f"too small ({area:.1f} m2 < {cfg.min_area_m2} m2)"
        else:
            status = "ok"
        out.append(Candidate(id=f"c{len(out) + 1:04d}", index=idx, footprint=poly, status=status,
                             height_m=float(np.percentile(height[idx], 95))))
    # a stable, spatial order: west to east, south to north of the footprint centre
    out.sort(key=lambda c: tuple(np.round(xyz[c.index, :2].mean(axis=0), 1)[::-1]))
    for i, c in enumerate(out):
        c.id = f"c{i + 1:04d}"
    return out


SHADOW_MAX_M = 3.0   # _join_shadowed: a wall's shadow joins clusters at most this much farther apart than the
                     # DBSCAN radius (a 5 m wall seen 30 deg off nadir)


def _border(xy: np.ndarray, labels: np.ndarray, cell: float) -> np.ndarray:
    """Whether each point (of a cluster, ``labels`` >= 0) lies in a ``cell``-sized square of the xy grid
    beside which (one of its four neighbours) no point of its cluster lies: the clusters' edges."""
    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64) + 1
    rows = int(ij[:, 1].max()) + 2
    n_lab = int(labels.max()) + 1
    code = (ij[:, 0] * rows + ij[:, 1]) * n_lab + labels
    taken = np.unique(code)
    edge = np.zeros(len(xy), dtype=bool)
    for step in (rows, -rows, 1, -1):
        edge |= ~np.isin(code + step * n_lab, taken)
    return edge


def _join_shadowed(xyz: np.ndarray, tall: np.ndarray, labels: np.ndarray, eps: float, shadow_tan: float,
                   min_pairs: int, min_points: int = 0, min_area_m2: float = 0.0) -> np.ndarray:
    """``labels`` (DBSCAN's, of the points ``xyz[tall]``) with clusters joined across a wall's shadow: a wall of
    height h hides up to h tan θ of the roof below it from a scan θ off nadir, and where that strip is wider
    than the DBSCAN radius ``eps`` a building's two levels come out as two clusters. Two clusters are one where
    at least ``min_pairs`` edge points of one (:func:`_border`, cells of eps / 2) have their nearest edge point
    of the other within eps + |Δz| ``shadow_tan`` (at most :data:`SHADOW_MAX_M` more) and no point of the whole
    cloud (ground, vegetation, anything the laser saw) lies within half their distance of their midpoint: an
    empty gap, not a street, a yard or a crown between two buildings. The same rule as the roof planes' neighbours beside a step
    (:func:`~gsrecon.geom.roofedges.shadow_pairs`). A shadow lies between two roofs: only clusters of
    ``min_points`` or more whose box in plan covers ``min_area_m2`` take part (not a pole or a crown's tip
    beside a wall)."""
    from scipy.spatial import cKDTree

    ks = np.unique(labels[labels >= 0])
    if len(ks) < 2 or shadow_tan <= 0:
        return labels
    own = np.flatnonzero(labels >= 0)
    pts = xyz[tall[own]]
    lab = labels[own]
    lo = {k: pts[lab == k].min(axis=0) for k in ks}
    hi = {k: pts[lab == k].max(axis=0) for k in ks}
    count = np.bincount(lab)
    ks = np.array([k for k in ks if count[k] >= min_points and np.prod(hi[k][:2] - lo[k][:2]) >= min_area_m2],
                  dtype=np.int64)
    if len(ks) < 2:
        return labels
    edge = _border(pts[:, :2], lab, eps / 2)
    by = {k: np.flatnonzero(edge & (lab == k)) for k in ks}
    trees, whole = {}, None

    def tree(k):
        if k not in trees:
            trees[k] = cKDTree(pts[by[k], :2])
        return trees[k]

    root = {int(k): int(k) for k in ks}

    def find(k):
        while root[k] != k:
            root[k] = root[root[k]]
            k = root[k]
        return k

    order = sorted(ks, key=lambda k: (lo[k][0], lo[k][1]))
    west = np.array([lo[k][0] for k in order])
    for n, i in enumerate(order):
        # sorted by their west edges: those that start farther east than any shadow reaches are not looked at
        last = int(np.searchsorted(west, hi[i][0] + eps + SHADOW_MAX_M, side="right"))
        for j in order[n + 1:last]:
            reach = eps + min((max(hi[i][2], hi[j][2]) - min(lo[i][2], lo[j][2])) * shadow_tan, SHADOW_MAX_M)
            if lo[j][0] - reach > hi[i][0] or lo[j][1] - reach > hi[i][1] or lo[i][1] - reach > hi[j][1] \
                    or find(int(i)) == find(int(j)):
                continue
            if not len(by[i]) or not len(by[j]):
                continue
            d, nn = tree(j).query(pts[by[i], :2], k=1, distance_upper_bound=reach)
            hit = np.isfinite(d)
            a, b = by[i][hit], by[j][nn[hit]]
            ok = d[hit] <= eps + np.minimum(np.abs(pts[a, 2] - pts[b, 2]) * shadow_tan, SHADOW_MAX_M)
            a, b = a[ok], b[ok]
            if len(a) < min_pairs:
                continue
            if whole is None:                          # every point of the cloud, built on first use
                whole = cKDTree(xyz[:, :2])
            mid = (pts[a, :2] + pts[b, :2]) / 2
            half = np.linalg.norm(pts[a, :2] - pts[b, :2], axis=1) / 2
            empty = whole.query_ball_point(mid, half * (1 - 1e-9), return_length=True) == 0
            if int(empty.sum()) >= min_pairs:
                root[find(int(j))] = find(int(i))
    joined = np.arange(len(count))
    joined[ks] = [find(int(k)) for k in ks]
    out = labels.copy()
    out[own] = joined[lab]
    return out


def _hull(xy: np.ndarray, cfg: CandidateConfig, spacing_m: float | None):
    """The cluster's outline: a concave hull whose longest edge is ``hull_edge_spacings`` point spacings
    (GEOS takes the limit as a ratio of the Delaunay edge-length range), else by ``hull_ratio``."""
    import shapely

    pts = shapely.MultiPoint(xy)
    if cfg.hull_edge_spacings and spacing_m and len(xy) >= 4:
        from scipy.spatial import Delaunay

        try:
            tri = Delaunay(xy).simplices
        except Exception:      # collinear or degenerate: the plain hull
            return pts.convex_hull
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        lengths = np.linalg.norm(xy[e[:, 0]] - xy[e[:, 1]], axis=1)
        lo, hi = float(lengths.min()), float(lengths.max())
        ratio = (cfg.hull_edge_spacings * spacing_m - lo) / (hi - lo) if hi > lo else 1.0
        return shapely.concave_hull(pts, ratio=float(np.clip(ratio, 0.0, 1.0)))
    return shapely.concave_hull(pts, ratio=cfg.hull_ratio) if cfg.hull_ratio < 1 else pts.convex_hull


def height_above(xyz: np.ndarray, dtm: np.ndarray, grid: RasterGrid) -> np.ndarray:
    """Normalised heights: z minus the bilinear DTM (NaN DTM pixels filled from their neighbours)."""
    return xyz[:, 2] - R.sample_bilinear(R.fill_smooth(dtm), grid, xyz[:, :2])


def ortho_crop(image: np.ndarray, grid: RasterGrid, footprint, margin_m: float = 1.0):
    """The orthophoto around ``footprint`` (+ ``margin_m``): (pixels, their grid), or None when the
    orthophoto does not cover it (fewer than 8 x 8 pixels in common)."""
    xmin, ymin, xmax, ymax = footprint.buffer(margin_m).bounds
    c0, r0 = grid.world_to_pixel(xmin, ymax)
    c1, r1 = grid.world_to_pixel(xmax, ymin)
    c0, r0 = max(0, int(np.floor(c0))), max(0, int(np.floor(r0)))
    c1, r1 = min(grid.width, int(np.ceil(c1)) + 1), min(grid.height, int(np.ceil(r1)) + 1)
    if c1 - c0 < 8 or r1 - r0 < 8:
        return None
    sub = RasterGrid(x0=grid.x0 + c0 * grid.gsd_m, y0=grid.y0 - r0 * grid.gsd_m, gsd_m=grid.gsd_m,
                     width=c1 - c0, height=r1 - r0)
    return np.asarray(image[r0:r1, c0:c1]), sub
