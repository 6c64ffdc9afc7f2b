"""The roof partition of a footprint, put together (:func:`partition_roof`, the steps of
:mod:`gsrecon.geom.roofs`), and its pinched vertices undone (:func:`fix_pinches`): where the roofs around a
vertex alternate high, low, high, low the solid would touch itself along a vertical edge."""

from __future__ import annotations

import math

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.geom.footprint import dominant_orientation
from gsrecon.geom.raster import point_spacing
from gsrecon.geom.roofs import (PartitionConfig, RoofPartition, arrangement, edges_between, expand_labels,
                                label_cells, merge_close_edges, plane_height)


def _pinched(order_heights: list[float], tol: float = 1e-6) -> bool:
    """Whether, at some height, the cells standing above it around a vertex form two or more separate
    arcs (the solid would touch itself along a vertical edge there: not a manifold)."""
    hs = sorted(set(round(h, 6) for h in order_heights if np.isfinite(h)))
    for lo, hi in zip(hs[:-1], hs[1:]):
        z = (lo + hi) / 2
        above = [h > z for h in order_heights]
        arcs = sum(1 for k in range(len(above)) if above[k] and not above[k - 1])
        if arcs >= 2:
            return True
    return False


def fix_pinches(footprint, cells: list, lab: np.ndarray, planes: list, max_passes: int = 10) -> np.ndarray:
    """Labels with no pinched vertex: where the roofs around a vertex alternate high, low, high, low
    (a saddle of steps), the smallest cell there that can take a neighbour's plane and so undo the
    pinch does. The outside of the footprint counts as a low cell."""
    import shapely

    lab = lab.copy()
    at: dict[tuple, list[int]] = {}
    for ci, cell in enumerate(cells):
        for p in np.asarray(cell.exterior.coords)[:-1]:
            at.setdefault((round(p[0], 6), round(p[1], 6)), []).append(ci)
    # the cells around each vertex in angular order, the outside (-1) among them: each cell's piece of a
    # 5 cm disk there, every vertex and cell at once (one GEOS call per step)
    verts = list(at)
    if not verts:
        return lab
    points = shapely.points(np.asarray(verts, dtype=np.float64))
    keep = shapely.distance(footprint.exterior, points) < 1e-6             # on the outline, or met by 3 cells
    keep |= np.array([len(at[v]) >= 3 for v in verts])
    if not keep.any():
        return lab
    verts = [v for v, k in zip(verts, keep) if k]
    disks = shapely.buffer(points[keep], 0.05, quad_segs=16)
    n_cells = np.array([len(at[v]) for v in verts])
    vi = np.repeat(np.arange(len(verts)), n_cells)
    ci = np.concatenate([at[v] for v in verts])
    pieces = shapely.intersection(np.asarray(cells, dtype=object)[ci], disks[vi])
    empty = shapely.is_empty(pieces)
    pxy = np.full((len(pieces), 2), np.nan)
    pxy[~empty] = shapely.get_coordinates(shapely.centroid(pieces[~empty]))
    gaps = shapely.difference(disks, footprint)
    gap_area = shapely.area(gaps)
    outside = gap_area > 1e-8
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
