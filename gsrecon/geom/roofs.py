"""LoD2.2 roofs over any footprint: the roof planes' partition of the footprint.

Lower envelopes (the roof is the minimum of its planes) are exact only for one convex part: an L, T or
U building's wing planes cut each other's wings, valleys are maxima, and stepped roofs are neither. So
the footprint is partitioned instead:

1. **Neighbouring planes.** Points the region growing left between planes (it stops short of folds)
   join the plane within ``expand_distance_m`` of them; two planes are neighbours where their points
   come within ``neighbour_m`` of each other in xy, the midpoints of those close pairs tracing the
   boundary between them. Beside a step the lower roof lies partly in the wall's shadow (a wall of
   height h hides up to h tan θ of it from a scan θ off nadir), so planes that are not neighbours so
   are neighbours too where their points come within ``neighbour_m`` + h tan ``shadow_deg`` of each
   other (h: the height between the planes there), their slopes within ``parallel_deg`` and no point of
   a third plane between (:func:`~gsrecon.geom.roofedges.shadow_pairs`).
2. **Edges.** For each pair of neighbours, the line where the two planes meet (projected to xy) is
   their common edge — ridge, hip, valley, break line — when the observed boundary lies within
   ``edge_offset_m`` of it. Otherwise (parallel planes, or planes that would meet far away) the boundary
   is a *step*: a vertical wall along the line fitted to the boundary midpoints, snapped to the
   footprint's dominant orientation. Near-duplicate lines are merged.
3. **Cells.** The footprint outline and every edge line (extended across the footprint) are noded and
   polygonised: an arrangement of cells that tiles the footprint exactly, every boundary a candidate edge.
4. **Labels.** Each cell takes a plane by minimising a data term (truncated |z − plane| of the points
   inside) plus a smoothness term (the height jump along boundaries shared with neighbouring cells),
   by iterated conditional modes.
5. **Solid.** Built directly as a 2.5D triangle mesh (:func:`gsrecon.geom.roofmesh.partition_mesh`): each cell's roof on its
   plane, a ground face, walls on the outline and wherever neighbouring cells' roofs differ.
   Neighbouring planes meet exactly on their common edges (the cell boundaries lie on the
   intersection lines); steps become walls. ``footprint.roof_solid`` (manifold3d cuts, the lower
   envelope) is the reference it is tested against on convex footprints.

:mod:`gsrecon.geom.roofedges` holds steps 1 (the neighbours) and 2 (the edges);
:func:`gsrecon.geom.roofpartition.partition_roof` runs the steps. The result is checked (closed,
consistently oriented, one piece) by the caller, and scored by the RMSE
of the roof points to the model.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from gsrecon.core.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class PartitionConfig:
    neighbour_m: float = 1.0          # points of two planes closer than this (xy) make them neighbours
    min_boundary_pairs: int = 4       # fewer close pairs than this: not neighbours
    shadow_deg: float = 30.0          # ... or closer than neighbour_m + step height x tan(this), nothing between
                                      # (airborne scanners look up to 20-30 deg off nadir)
    edge_offset_m: float = 0.6        # median distance of the boundary to the planes' intersection line
    parallel_deg: float = 3.0         # planes whose slopes differ less than this meet in a step
    merge_deg: float = 3.0            # edge lines this parallel ...
    merge_m: float = 0.3              # ... and this close across the footprint are one line
    snap_deg: float = 15.0            # step lines within this of the dominant orientation are snapped
    expand_distance_m: float = 0.2    # unlabelled points this close to a neighbouring plane join it
    min_region_m2: float = 1.0        # a plane's connected region smaller than this joins a neighbour
    smooth_weight: float = 0.5        # cell labelling: a jump along 1 m of boundary costs as a strip this wide
    residual_cap_m: float = 1.0       # cell labelling: |z - plane| truncated here
    min_cell_points: int = 3          # a cell with fewer points inside is judged on its nearest points
    nearest_points: int = 8

    def __post_init__(self):
        if not (self.neighbour_m > 0 and self.edge_offset_m > 0 and self.residual_cap_m > 0):
            raise ConfigError("roof partition: neighbour_m, edge_offset_m and residual_cap_m must be > 0")
        if not 0 <= self.shadow_deg < 90:
            raise ConfigError(f"roof partition: shadow_deg must be in [0, 90), not {self.shadow_deg}")


@dataclasses.dataclass
class Edge:
    i: int
    j: int
    kind: str                # "meet" (ridge/hip/valley/break: the planes' intersection line) or "step"
    point: np.ndarray        # a point of the line (xy)
    direction: np.ndarray    # unit direction (xy)
    pairs: int               # close point pairs along the boundary


@dataclasses.dataclass
class RoofPartition:
    cells: list              # shapely Polygons tiling the footprint
    cell_plane: np.ndarray   # the plane index of each cell
    edges: list[Edge]

    @property
    def n_cells(self) -> int:
        return len(self.cells)

    @functools.cached_property
    def regions(self) -> list:
        """(shapely Polygon or MultiPolygon, plane index), one per plane used: its cells merged."""
        import shapely

        return [(shapely.union_all([c for c, l in zip(self.cells, self.cell_plane) if l == k]), int(k))
                for k in np.unique(self.cell_plane)]

    def plane_of(self, xy: np.ndarray) -> np.ndarray:
        """Index of the plane over each of ``xy`` [N, 2] (-1 outside every region)."""
        import shapely

        out = np.full(len(xy), -1, dtype=np.int64)
        for poly, k in self.regions:
            out[shapely.contains_xy(poly, xy[:, 0], xy[:, 1]) & (out < 0)] = k
        return out


def plane_z(normal: np.ndarray, d: float, xy: np.ndarray) -> np.ndarray:
    """Heights of the plane n.x + d = 0 (n up) over ``xy`` [N, 2]."""
    return -(xy @ np.asarray(normal[:2]) + d) / normal[2]


def plane_height(normal: np.ndarray, d: float, x: float, y: float) -> float:
    """:func:`plane_z` at one point, in Python floats (a numpy call per vertex costs 20x more)."""
    return -(float(x) * float(normal[0]) + float(y) * float(normal[1]) + float(d)) / float(normal[2])


def _gradient(normal, d):
    """(gx, gy, c) with z = c + gx x + gy y."""
    return -normal[0] / normal[2], -normal[1] / normal[2], -d / normal[2]


def expand_labels(xyz: np.ndarray, labels: np.ndarray, planes: list[tuple[np.ndarray, float]],
                  distance_m: float, radius_m: float) -> np.ndarray:
    """Unlabelled points (-1) given to the plane they lie closest to, when within ``distance_m`` of it
    and within ``radius_m`` (xy) of one of its points. Region growing stops short of folds (k-NN normals
    mix there), leaving a strip between neighbouring planes; this closes it."""
    from scipy.spatial import cKDTree

    out = labels.copy()
    free = np.flatnonzero(labels < 0)
    if not len(free):
        return out
    best = np.full(len(free), np.inf)
    for k, (n, d) in enumerate(planes):
        own = np.flatnonzero(labels == k)
        if not len(own):
            continue
        r = np.abs(xyz[free, 2] - plane_z(n, d, xyz[free, :2])) * abs(float(n[2]))   # distance to the plane
        near = np.isfinite(cKDTree(xyz[own, :2]).query(xyz[free, :2], k=1, distance_upper_bound=radius_m)[0])
        take = near & (r <= distance_m) & (r < best)
        best[take] = r[take]
        out[free[take]] = k
    return out


def arrangement(footprint, edges: list[Edge]) -> list:
    """The cells (shapely Polygons) into which the edge lines cut the footprint."""
    import shapely

    minx, miny, maxx, maxy = footprint.bounds
    reach = 2.0 * math.hypot(maxx - minx, maxy - miny) + 1.0
    lines = [footprint.exterior] + [shapely.LineString([e.point - reach * e.direction, e.point + reach * e.direction])
                                    for e in edges]
    lines += list(footprint.interiors)
    noded = shapely.unary_union(lines)
    cells = [c for c in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
             if c.area > 1e-6 and footprint.contains(c.representative_point())]
    return cells


def label_cells(cells: list, planes: list[tuple[np.ndarray, float]], xyz: np.ndarray,
                cfg: PartitionConfig) -> np.ndarray:
    """The plane of each cell, minimising data + smoothness (iterated conditional modes from the
    data-only labels):

    - data: over the points inside the cell, sum of min(|z - plane|, ``residual_cap_m``);
    - smoothness: over each boundary shared with a neighbouring cell, ``smooth_weight`` x point density x
      the integral of the height jump between the two cells' planes along it, capped like the residuals
      (a true step is no worse than a wrong point) — zero on a ridge, hip or valley (the planes meet
      there), large for a sliver whose plane stands off its neighbours.

    A cell with no point inside starts from the points nearest it."""
    import shapely
    from scipy.spatial import cKDTree

    n_planes = len(planes)
    # every point's capped residual to every plane, summed per cell it lies inside (the cells do not
    # overlap; a point on a boundary is inside none)
    resid = np.minimum(np.abs(xyz[:, 2, None] - np.stack([plane_z(n, d, xyz[:, :2]) for n, d in planes], axis=1)),
                       cfg.residual_cap_m)                                          # [N, P]
    # (the points' tree queried by the cells, each cell prepared once, then in the order of the points)
    owner, pt = shapely.STRtree(shapely.points(xyz[:, :2])).query(np.asarray(cells, dtype=object),
                                                                  predicate="contains")
    order = np.lexsort((owner, pt))
    pt, owner = pt[order], owner[order]
    data = np.stack([np.bincount(owner, weights=resid[pt, j], minlength=len(cells)) for j in range(n_planes)],
                    axis=1) if n_planes else np.zeros((len(cells), 0))
    count = np.bincount(owner, minlength=len(cells))
    tree = cKDTree(xyz[:, :2])
    k = min(cfg.nearest_points, len(xyz))
    few = np.flatnonzero(count < cfg.min_cell_points)   # initial guess only: no data term to speak of
    if len(few) and n_planes:
        rp = shapely.get_coordinates(shapely.point_on_surface(np.asarray(cells, dtype=object)[few]))
        nn = tree.query(rp, k=k)[1].reshape(len(few), -1)
        q = xyz[nn.ravel()]                                                        # [C k, 3]
        # per plane, the mean distance of each cell's k points (a [C, k] row each, as one cell's mean)
        near = np.stack([np.abs(q[:, 2] - plane_z(n, d, q[:, :2])).reshape(nn.shape).mean(axis=1)
                         for n, d in planes], axis=1)                             # [C, P]
        data[few] += 1e-6 * near
    area = sum(c.area for c in cells)
    density = len(xyz) / max(area, 1e-9)
    jumps = _boundary_jumps(cells, planes, cfg.residual_cap_m)
    neigh = {a: [] for a in range(len(cells))}
    for (a, b), J in jumps.items():
        neigh[a].append((b, J))
        neigh[b].append((a, J.T))
    w = cfg.smooth_weight * density
    lab = data.argmin(axis=1)
    # each cell's neighbours and w x their jump matrices stacked: its cost for every plane is its data row
    # plus each neighbour's column (in neighbour order)
    nb = [np.array([b for b, _ in neigh[a]], dtype=np.int64) for a in range(len(cells))]
    wj = [np.stack([w * J for _, J in neigh[a]]) if neigh[a] else np.zeros((0, n_planes, n_planes))
          for a in range(len(cells))]
    lab = icm(data, wj, nb, lab)
    # regions (connected cells of one plane) smaller than min_region_m2 take the neighbouring plane
    # that costs least: slivers and corner crumbs of a plane whose face lies elsewhere
    areas = np.array([c.area for c in cells])
    for _ in range(5):
        changed = False
        for comp in _components(lab, neigh):
            if areas[comp].sum() >= cfg.min_region_m2:
                continue
            inside = set(comp)
            cand = {int(lab[b]) for a in comp for b, _ in neigh[a] if b not in inside}
            if not cand:
                continue

            def cost(lb):
                return sum(data[a][lb] + w * sum(J[lb, lab[b]] for b, J in neigh[a] if b not in inside) for a in comp)

            best = min(sorted(cand), key=cost)
            lab[comp] = best
            changed = True
        if not changed:
            break
    return lab


def icm(data: np.ndarray, wj: list, nb: list, lab: np.ndarray, sweeps: int = 20,
        every_cell: bool = False) -> np.ndarray:
    """Iterated conditional modes over cells: cell by cell, in order, each takes the label of the least
    cost, its ``data`` row plus, for each neighbour ``nb[a][i]``, the column ``wj[a][i][:, lab[nb[a][i]]]``
    (summed in neighbour order), where that is lower than its own label's by more than 1e-12; up to
    ``sweeps`` sweeps, until one changes nothing. ``lab`` is changed in place and returned.

    A cell none of whose neighbours changed since it was last looked at would stay as it is, so only the
    others are looked at again: the same sweeps and the same changes as looking at every cell every sweep
    (``every_cell``, the reference it is tested against)."""
    rows = [np.arange(len(b)) for b in nb]
    stale = np.ones(len(data), dtype=bool)
    for _ in range(sweeps):
        changed = 0
        for a in range(len(data)):
            if not (stale[a] or every_cell):
                continue
            stale[a] = False
            # (a running sum, row after row: the same additions in the same order as one by one)
            cost = np.cumsum(np.vstack([data[a][None], wj[a][rows[a], :, lab[nb[a]]]]), axis=0)[-1]
            best = int(np.argmin(cost))
            if best != lab[a] and cost[best] < cost[lab[a]] - 1e-12:
                lab[a] = best
                stale[nb[a]] = True
                changed += 1
        if not changed:
            break
    return lab


JUMP_PAIRS = 256     # cell pairs per block of _boundary_jumps


def _boundary_jumps(cells: list, planes: list[tuple[np.ndarray, float]], cap: float) -> dict:
    """(a, b) with a < b for every two cells that share a boundary line -> [P, P]: the mean over 5 points
    along the line of min(|z_la - z_lb|, ``cap``), times the line's length. The cells of an arrangement are
    noded: two neighbours share a segment of their rings, end points equal, and it is the whole of their
    common boundary. Every pair at once from the rings' segments, the planes' heights at every sample in
    one pass (in pairs ordered by a, then b)."""
    import shapely

    rings = shapely.get_exterior_ring(np.asarray(cells, dtype=object))
    xy, owner = shapely.get_coordinates(rings, return_index=True)
    seg = np.flatnonzero(owner[1:] == owner[:-1])              # row i to i + 1: a segment of one ring
    p, q, cell = xy[seg], xy[seg + 1], owner[seg]
    flip = (p[:, 0] > q[:, 0]) | ((p[:, 0] == q[:, 0]) & (p[:, 1] > q[:, 1]))
    lo, hi = np.where(flip[:, None], q, p), np.where(flip[:, None], p, q)
    _, inv, count = np.unique(np.concatenate([lo, hi], axis=1), axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    two = count[inv] == 2
    rows = np.flatnonzero(two)[np.argsort(inv[two], kind="stable")].reshape(-1, 2)   # the two sides of a segment
    a, b = np.sort(cell[rows], axis=1).T
    start, end = lo[rows[:, 0]], hi[rows[:, 0]]
    length = np.hypot(*(end - start).T)
    on = (length >= 1e-6) & (a != b)
    order = np.lexsort((b[on], a[on]))
    a, b, start, end, length = a[on][order], b[on][order], start[on][order], end[on][order], length[on][order]
    if not len(a):
        return {}
    t = np.linspace(0, 1, 5)
    xy = (start[:, None, :] + t[None, :, None] * (end - start)[:, None, :]).reshape(-1, 2)
    z = np.stack([plane_z(n, d, xy) for n, d in planes], axis=1)                       # [S, P]
    # a pair may share more than one segment: the mean over all their samples, times their length
    first = np.flatnonzero(np.r_[True, (a[1:] != a[:-1]) | (b[1:] != b[:-1])])
    n_seg = np.diff(np.r_[first, len(a)])
    total = np.add.reduceat(length, first)
    out = {}
    # the [S, P, P] jumps a few hundred pairs at a time (all at once they reach hundreds of MB at 30
    # planes); each pair's samples are summed as one block, in their order, either way
    for lo_pair in range(0, len(first), JUMP_PAIRS):
        hi_pair = min(lo_pair + JUMP_PAIRS, len(first))
        s0 = first[lo_pair] * len(t)
        s1 = first[hi_pair] * len(t) if hi_pair < len(first) else len(z)
        jump = z[s0:s1, :, None] - z[s0:s1, None, :]                                    # [S, P, P]
        np.minimum(np.abs(jump, out=jump), cap, out=jump)
        mean = np.add.reduceat(jump, first[lo_pair:hi_pair] * len(t) - s0, axis=0)
        mean /= (n_seg[lo_pair:hi_pair] * len(t))[:, None, None]
        for i in range(lo_pair, hi_pair):
            out[int(a[first[i]]), int(b[first[i]])] = mean[i - lo_pair] * total[i]
    return out


def _components(lab: np.ndarray, neigh: dict) -> list[np.ndarray]:
    """Connected groups of same-label cells."""
    seen = np.zeros(len(lab), dtype=bool)
    out = []
    for s0 in range(len(lab)):
        if seen[s0]:
            continue
        stack, comp = [s0], []
        seen[s0] = True
        while stack:
            a = stack.pop()
            comp.append(a)
            for b, _ in neigh[a]:
                if not seen[b] and lab[b] == lab[a]:
                    seen[b] = True
                    stack.append(b)
        out.append(np.asarray(comp))
    return out


def _best_plane(planes, p: np.ndarray, cap: float) -> int:
    cost = [np.minimum(np.abs(p[:, 2] - plane_z(n, d, p[:, :2])), cap).mean() for n, d in planes]
    return int(np.argmin(cost))
