"""The roof partition of a footprint, put together (:func:`partition_roof`, the steps of
:mod:`gsrecon.geom.roofs`), and its pinched vertices undone (:func:`fix_pinches`): where the roofs around a
vertex alternate high, low, high, low the solid would touch itself along a vertical edge."""

from __future__ import annotations

import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.geom.footprint import dominant_orientation
from gsrecon.geom.raster import point_spacing
from gsrecon.geom.roofedges import edges_between, merge_close_edges
from gsrecon.geom.roofs import (PartitionConfig, RoofPartition, arrangement, expand_labels, label_cells,
                                plane_height)


# roofs closer than this at a vertex are one height there: the solid over them is valid as it is (checked on
# the file's 1 mm grid, four cells alternating two planes 0.5 mm apart at their corner make a closed shell;
# 0.8 mm apart, they do not)
PINCH_TOL_M = 1e-4


def _pinched(order_heights: list[float], tol: float = PINCH_TOL_M) -> bool:
    """Whether, at some height, the cells standing above it around a vertex form two or more separate
    arcs (the solid would touch itself along a vertical edge there: not a manifold). Heights within ``tol``
    of each other are one (:data:`PINCH_TOL_M`): where lines cross almost at one point, the planes of the
    cells around the merged vertex differ there by micrometres, and no pinch is there to undo."""
    hs = sorted(h for h in order_heights if np.isfinite(h))
    for lo, hi in zip(hs[:-1], hs[1:]):
        if hi - lo <= tol:
            continue
        z = (lo + hi) / 2
        above = [h > z for h in order_heights]
        arcs = sum(1 for k in range(len(above)) if above[k] and not above[k - 1])
        if arcs >= 2:
            return True
    return False


GAP_RADIUS_M = 0.05      # vertex_rings: the disk whose part outside the footprint gives the outside's direction


def vertex_rings(footprint, cells: list) -> dict[tuple, list[int]]:
    """The cells around each vertex where four or more meet, in angular order: vertex (x, y rounded to
    1 µm) -> cell indices, the outside of the footprint (-1) among them. A vertex counts where it lies on
    the outline or three or more cells have it as a corner. Each cell's direction at its corner is the
    bisector of its angle there (what the centroid of its piece of a small disk around the corner gives:
    :func:`vertex_rings_by_disks`, the reference), every corner at once from the cells' rings; the
    outside's is the centroid of the 5 cm disk's part outside the footprint, measured only at vertices
    within 5 cm of the outline (elsewhere that part is empty)."""
    import shapely

    if not cells:
        return {}
    rings = shapely.get_exterior_ring(np.asarray(cells, dtype=object))
    xy, owner = shapely.get_coordinates(rings, return_index=True)
    closing = np.r_[owner[1:] != owner[:-1], True]             # each ring's last point repeats its first
    xy, owner = xy[~closing], owner[~closing]
    uniq, first_row, kid = np.unique(np.round(xy, 6), axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first_row, kind="stable")            # vertices in order of first appearance
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    kid = rank[kid.ravel()]
    verts_xy = uniq[order]
    count = np.bincount(kid, minlength=len(verts_xy))        # corners at each vertex
    # a ring's corners that round to its previous corner's vertex are that corner (a piece of the same
    # cell there): each cell's corner once, its angle between the ring's neighbours of another vertex
    size, base, pos = _ring_positions(owner)
    n = np.repeat(size, size)
    again = (kid == kid[base + (pos - 1) % n]) & (n > 1)
    xy, owner, kid = xy[~again], owner[~again], kid[~again]
    size, base, pos = _ring_positions(owner)
    n = np.repeat(size, size)
    prev, nxt = xy[base + (pos - 1) % n], xy[base + (pos + 1) % n]
    to_prev = np.arctan2(prev[:, 1] - xy[:, 1], prev[:, 0] - xy[:, 0])
    to_next = np.arctan2(nxt[:, 1] - xy[:, 1], nxt[:, 0] - xy[:, 0])
    ccw = shapely.is_ccw(rings)[owner]              # inside lies counter-clockwise from next to prev (ccw)
    lo, hi = np.where(ccw, to_next, to_prev), np.where(ccw, to_prev, to_next)
    bisector = lo + np.mod(hi - lo, 2 * math.pi) / 2
    points = shapely.points(verts_xy)
    keep = (shapely.distance(footprint.exterior, points) < 1e-6) | (count >= 3)
    near = keep & (shapely.distance(footprint.boundary, points) < GAP_RADIUS_M + 1e-6)
    gap_dir = np.full(len(verts_xy), np.nan)
    if near.any():
        gaps = shapely.difference(shapely.buffer(points[near], GAP_RADIUS_M, quad_segs=16), footprint)
        out = shapely.area(gaps) > 1e-8
        g = np.full((len(gaps), 2), np.nan)
        g[out] = shapely.get_coordinates(shapely.centroid(gaps[out]))
        v = verts_xy[near]
        gap_dir[near] = np.where(out, np.arctan2(g[:, 1] - v[:, 1], g[:, 0] - v[:, 0]), np.nan)
    rows = np.argsort(kid, kind="stable")                    # each vertex's corners in scan order
    starts = np.r_[0, np.cumsum(np.bincount(kid, minlength=len(verts_xy)))]
    result = {}
    for k in np.flatnonzero(keep):
        r = rows[starts[k]:starts[k + 1]]
        items = list(zip(bisector[r].tolist(), owner[r].tolist()))
        if np.isfinite(gap_dir[k]):
            items.append((float(gap_dir[k]), -1))
        if len(items) >= 4:
            result[(verts_xy[k, 0], verts_xy[k, 1])] = [c for _, c in sorted(items)]
    return result


def _ring_positions(owner: np.ndarray) -> tuple:
    """Of rows grouped by ring (``owner``): each ring's size, and each row's ring start and position in its
    ring."""
    first = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]])
    size = np.diff(np.r_[first, len(owner)])
    base = np.repeat(first, size)
    return size, base, np.arange(len(owner)) - base


def vertex_rings_by_disks(footprint, cells: list) -> dict[tuple, list[int]]:
    """:func:`vertex_rings` the slow way, its reference: each cell's direction at a vertex the centroid of
    its piece of a 5 cm disk there (one GEOS intersection per corner)."""
    import shapely

    at: dict[tuple, list[int]] = {}
    for ci, cell in enumerate(cells):
        for p in np.asarray(cell.exterior.coords)[:-1]:
            at.setdefault((round(p[0], 6), round(p[1], 6)), []).append(ci)
    verts = list(at)
    if not verts:
        return {}
    points = shapely.points(np.asarray(verts, dtype=np.float64))
    keep = shapely.distance(footprint.exterior, points) < 1e-6             # on the outline, or met by 3 cells
    keep |= np.array([len(at[v]) >= 3 for v in verts])
    if not keep.any():
        return {}
    verts = [v for v, k in zip(verts, keep) if k]
    disks = shapely.buffer(points[keep], GAP_RADIUS_M, quad_segs=16)
    n_cells = np.array([len(at[v]) for v in verts])
    vi = np.repeat(np.arange(len(verts)), n_cells)
    ci = np.concatenate([at[v] for v in verts])
    pieces = shapely.intersection(np.asarray(cells, dtype=object)[ci], disks[vi])
    empty = shapely.is_empty(pieces)
    pxy = np.full((len(pieces), 2), np.nan)
    pxy[~empty] = shapely.get_coordinates(shapely.centroid(pieces[~empty]))
    gaps = shapely.difference(disks, footprint)
    outside = shapely.area(gaps) > 1e-8
    gxy = np.full((len(gaps), 2), np.nan)
    gxy[outside] = shapely.get_coordinates(shapely.centroid(gaps[outside]))
    rings = {}
    start = np.r_[0, np.cumsum(n_cells)]
    for k, v in enumerate(verts):
        items = [(math.atan2(pxy[j, 1] - v[1], pxy[j, 0] - v[0]), int(ci[j])) for j in range(start[k], start[k + 1])
                 if not empty[j]]
        if outside[k]:
            items.append((math.atan2(gxy[k, 1] - v[1], gxy[k, 0] - v[0]), -1))
        if len(items) >= 4:
            rings[v] = [c for _, c in sorted(items)]
    return rings


def fix_pinches(footprint, cells: list, lab: np.ndarray, planes: list, max_passes: int = 10) -> np.ndarray:
    """Labels with no pinched vertex: where the roofs around a vertex alternate high, low, high, low
    (a saddle of steps), the smallest cell there that can take a neighbour's plane and so undo the
    pinch does. The outside of the footprint counts as a low cell (the vertices and the cells around
    them: :func:`vertex_rings`)."""
    lab = lab.copy()
    rings = vertex_rings(footprint, cells)

    def heights(v, order, labels):
        return [-np.inf if ci < 0 else plane_height(*planes[labels[ci]], *v) for ci in order]

    for _ in range(max_passes):
        changed = False
        for v, order in rings.items():
            if not _pinched(heights(v, order, lab)):
                continue
            options = []
            for ci in order:
                if ci < 0:
                    continue
                for cand in {lab[o] for o in order if o >= 0 and lab[o] != lab[ci]}:
                    trial = lab.copy()
                    trial[ci] = cand
                    if not _pinched(heights(v, order, trial)):
                        options.append((cells[ci].area, ci, int(cand)))
            if options:
                _, ci, cand = min(options)
                lab[ci] = cand
                changed = True
        if not changed:
            break
    return lab


def partition_roof(footprint, planes: list[tuple[np.ndarray, float]], xyz: np.ndarray, labels: np.ndarray,
                   cfg: PartitionConfig = PartitionConfig(), theta: float | None = None) -> RoofPartition:
    """The footprint cut into one region per roof plane used. ``xyz`` are the building's points,
    ``labels`` their plane index (-1: on no plane)."""
    if not planes:
        raise InputDataError("roof partition: no roof planes")
    if footprint.geom_type != "Polygon":
        raise InputDataError(f"roof partition: the footprint is a {footprint.geom_type}, not one polygon")
    if theta is None:
        theta = dominant_orientation(np.asarray(footprint.exterior.coords))
    labels = expand_labels(xyz, labels, planes, cfg.expand_distance_m, cfg.neighbour_m)

    edges = edges_between(planes, xyz, labels, theta, cfg, point_spacing(xyz))
    lines = merge_close_edges(edges, footprint, cfg.merge_deg, cfg.merge_m, planes)
    cells = arrangement(footprint, lines)
    if not cells:
        raise InputDataError("roof partition: the footprint has no cells")
    lab = label_cells(cells, planes, xyz, cfg)
    lab = fix_pinches(footprint, cells, lab, planes)
    return RoofPartition(cells, lab, edges)
