"""Chimneys on a LoD2.2 roof: compact clusters of points standing above the roof model, each a box
unioned into the solid (manifold3d) where the solid stays valid."""

from __future__ import annotations

import dataclasses

import manifold3d
import numpy as np
import shapely

from gsrecon.core.cluster import dbscan
from gsrecon.core.errors import InputDataError
from gsrecon.core.io.cityjson import check_solid
from gsrecon.geom.footprint import dominant_orientation, solid_from_manifold
from gsrecon.geom.model import RoofModel
from gsrecon.geom.roofs import plane_height


@dataclasses.dataclass(frozen=True)
class ChimneyConfig:
    min_points: int = 3                # points above the roof that make a chimney (0 = no chimneys)
    min_height_m: float = 0.5
    min_side_m: float = 0.3
    max_side_m: float = 2.0


def chimney_boxes(pts: np.ndarray, residual: np.ndarray, theta: float, cfg: ChimneyConfig,
                  tol: float = 0.15, spacing_m: float | None = None) -> list[tuple]:
    """Chimneys as (footprint polygon, top z): compact clusters of points standing more than
    ``min_height_m`` above the roof model, at one height (within ``tol``, the plane tolerance, of their
    median). Each top is a box aligned with the building (``theta``), at least ``min_side_m`` a side, its
    sides placed by :func:`_box_sides`."""

    hi = np.flatnonzero(np.nan_to_num(residual, nan=-np.inf) > cfg.min_height_m)
    if len(hi) < cfg.min_points:
        return []
    low = np.flatnonzero(np.nan_to_num(residual, nan=np.inf) <= cfg.min_height_m)   # the roof's own points
    lab = dbscan(pts[hi, :2], 1.0, cfg.min_points)
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    uv_low = pts[low, :2] @ R
    out = []
    for k in np.unique(lab[lab >= 0]):
        p = pts[hi[lab == k]]
        top = float(np.median(p[:, 2]))
        p = p[np.abs(p[:, 2] - top) <= tol]    # the top's points (those on its sides are not uniform)
        n = len(p)
        if n < cfg.min_points:
            continue
        uv = p[:, :2] @ R                      # building-aligned coordinates
        lo, up = uv.min(axis=0), uv.max(axis=0)
        if (up - lo).max() > cfg.max_side_m:
            continue
        lo, up = _box_sides(uv, uv_low, spacing_m if spacing_m else (up - lo) / max(n - 1, 1))
        grow = np.maximum(cfg.min_side_m - (up - lo), 0.0) / 2
        lo, up = lo - grow, up + grow
        corners = np.array([[lo[0], lo[1]], [up[0], lo[1]], [up[0], up[1]], [lo[0], up[1]]])
        out.append((shapely.Polygon(corners @ R.T), top))
    return out


def _box_sides(uv: np.ndarray, uv_low: np.ndarray, spacing) -> tuple[np.ndarray, np.ndarray]:
    """The low and high sides, per axis, of the box of a chimney top's points ``uv`` (building-aligned
    coordinates) among the roof's own points ``uv_low``. Each side lies beyond the outermost top point, half
    way to the nearest roof point beyond it across the top's width (the edge lies between the last point in
    and the first point out), and at most half the point spacing beyond it: where no roof point is that
    near (the chimney's lidar shadow), the edge is no farther from the last point in than a scan line is."""
    lo, up = uv.min(axis=0), uv.max(axis=0)
    half = np.broadcast_to(np.asarray(spacing, dtype=np.float64) / 2, (2,))
    lo_out, up_out = lo - half, up + half
    for a in (0, 1):
        b = 1 - a
        across = uv_low[(uv_low[:, b] >= lo[b]) & (uv_low[:, b] <= up[b]), a]
        below, above = across[across < lo[a]], across[across > up[a]]
        if len(below):
            lo_out[a] = max(lo_out[a], (lo[a] + below.max()) / 2)
        if len(above):
            up_out[a] = min(up_out[a], (up[a] + above.min()) / 2)
    return lo_out, up_out


def _ring_samples(poly, step: float = 0.25) -> np.ndarray:
    ring = poly.exterior
    return np.array([ring.interpolate(d).coords[0] for d in np.arange(0.0, ring.length, step)])


def add_chimneys(bid: str, model: RoofModel, pts: np.ndarray, fp, cfg: ChimneyConfig,
                 tol: float = 0.15, spacing_m: float | None = None) -> RoofModel:
    """The model with its chimney boxes (:func:`chimney_boxes`, ``tol`` the plane tolerance) unioned in
    (manifold3d); a chimney that would break the solid is left out (each solid with a chimney passes
    :func:`check_solid`, as the model's own did)."""
    import shapely

    boxes = chimney_boxes(pts, model.residual, dominant_orientation(np.asarray(fp.exterior.coords)), cfg, tol,
                          spacing_m)
    if not boxes:
        return model
    v, t = model.mesh
    # coincident vertices under two indices (partition corners met twice) are one for trimesh's check,
    # four open edges for manifold3d
    v, inv = np.unique(np.round(np.asarray(v, dtype=np.float64), 9), axis=0, return_inverse=True)
    t = inv.reshape(-1)[np.asarray(t)]
    try:
        solid_m = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.ascontiguousarray(v, dtype=np.float64),
                                                        tri_verts=np.ascontiguousarray(t, dtype=np.uint32)))
    except manifold3d.ManifoldError as e:     # a valid solid manifold3d cannot take (an edge of 4 faces)
        return dataclasses.replace(model, note=model.note + f", {len(boxes)} chimney(s) left out (manifold3d: {e})")
    if solid_m.is_empty():
        return model
    added = 0
    for poly, top in boxes:
        if not fp.contains(poly):
            continue
        ring = np.asarray(shapely.orient_polygons(poly).exterior.coords)[:-1]
        k = model.partition.plane_of(ring)
        if (k < 0).any():
            continue
        roof = min(plane_height(*model.planes[kk], *ring[i]) for i, kk in enumerate(k))
        # a chimney stands above every roof around it; points above their own cell only (a step put a
        # little off, a mislabelled cell) are not one
        around = _ring_samples(poly.buffer(0.5, join_style="mitre"))
        ka = model.partition.plane_of(around)
        near_roof = max((plane_height(*model.planes[kk], *around[i]) for i, kk in enumerate(ka) if kk >= 0),
                        default=roof)
        if top < near_roof + 0.3:
            continue
        bottom = roof - 0.5
        box = manifold3d.Manifold.extrude(manifold3d.CrossSection([ring]), top - bottom).translate((0.0, 0.0, bottom))
        trial = solid_m + box
        try:
            sol = solid_from_manifold(bid, trial)
        except (InputDataError, ValueError):
            continue
        if check_solid(sol):
            continue
        solid_m, added = trial, added + 1
        model = dataclasses.replace(model, solid=sol)
    if added:
        model = dataclasses.replace(model, chimneys=added, note=model.note + f", {added} chimney(s)")
    return model
