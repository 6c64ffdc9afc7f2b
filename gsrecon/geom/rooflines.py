"""Stepped block model A (LoD1.3) from orthophoto roof lines; the blocks are made as in :mod:`gsrecon.geom.stepped`.

**Model A, ``lines``** (uav-orthophoto-pointcloud-buildings §2.4–2.5): the orthophoto is cropped to the
building; OpenCV's line segment detector finds its edges; the segments are clustered by direction into
the roof's dominant orientations (those within ``direction_deg`` of the footprint's own axes snapped to
them), collinear and close parallel segments merged, gaps up to ``gap_m`` bridged, short segments and
those on the outline dropped. The refined lines are extended across the footprint and intersected into
cells. Each cell is gridded (``cell_m``); the highest point per grid cell is its height (eq. 2) and the
median of those heights is the cell's height (``cell_height="mode"`` is the paper's frequency rule of
§2.5; on sloped roofs the mode of a uniform slope is any of its heights, and the median was closer on the
development towns).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.geom.candidates import ortho_crop
from gsrecon.geom.footprint import dominant_orientation
from gsrecon.geom.roofs import Edge, arrangement
from gsrecon.geom.stepped import StepConfig, grid_max, merge_blocks, mode_height, stepped_solid


@dataclasses.dataclass
class Line:
    point: np.ndarray       # a point on the line (xy)
    direction: np.ndarray   # unit (xy)
    length: float           # of the refined segment (before extension)


def detect_segments(image: np.ndarray, grid, footprint, margin_m: float) -> np.ndarray:
    """Line segments [K, 4] (x1, y1, x2, y2, metres) that OpenCV's LSD finds in the orthophoto crop around
    ``footprint``; empty when the orthophoto does not cover it."""
    import cv2

    cropped = ortho_crop(image, grid, footprint, margin_m)
    if cropped is None:
        return np.zeros((0, 4))
    crop, sub = cropped
    if crop.ndim == 3:
        crop = crop[..., :3].mean(axis=2)
    if crop.dtype != np.uint8:
        hi = float(np.nanmax(crop)) or 1.0
        crop = crop * (255.0 / hi) if hi > 1.0 else crop * 255.0
    gray = np.clip(np.nan_to_num(crop), 0, 255).astype(np.uint8)
    found = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD).detect(gray)[0]
    if found is None:
        return np.zeros((0, 4))
    s = found.reshape(-1, 4).astype(np.float64)
    x1, y1 = sub.pixel_to_world(s[:, 0], s[:, 1])
    x2, y2 = sub.pixel_to_world(s[:, 2], s[:, 3])
    return np.stack([x1, y1, x2, y2], axis=1)


def _angle_diff(a, b):
    """|a - b| for undirected angles (modulo pi), in [0, pi/2]."""
    return np.abs((np.asarray(a) - np.asarray(b) + math.pi / 2) % math.pi - math.pi / 2)


def dominant_directions(angles: np.ndarray, weights: np.ndarray, tol: float, theta: float | None = None,
                        min_share: float = 0.1) -> list[float]:
    """Direction clusters of undirected ``angles`` (radians), strongest first: the angle with the most
    length within ``tol`` seeds a cluster, its members leave, repeat while the rest holds at least
    ``min_share`` of the total. A cluster within ``tol`` of ``theta`` or ``theta + pi/2`` is snapped to it."""
    left = np.ones(len(angles), dtype=bool)
    total = float(weights.sum())
    out = []
    diff = _angle_diff(angles[:, None], angles[None, :])
    while left.any() and weights[left].sum() >= min_share * total:
        score = ((diff < tol) & left[None, :]) @ weights
        score[~left] = -1
        seed = int(np.argmax(score))
        members = left & (diff[seed] < tol)
        w = weights[members]
        a = 0.5 * math.atan2(float(w @ np.sin(2 * angles[members])), float(w @ np.cos(2 * angles[members])))
        if theta is not None:
            for axis in (theta, theta + math.pi / 2):
                if _angle_diff(a, axis) < tol:
                    a = axis
        out.append(a % math.pi)
        left &= ~members
    return out


def refine_lines(segments: np.ndarray, footprint, theta: float, cfg: StepConfig) -> list[Line]:
    """Model A's refinement: direction clusters, snapped segments, collinear/close parallel ones merged
    with gaps bridged, short ones and the outline dropped."""
    import shapely

    if len(segments) == 0:
        return []
    p, q = segments[:, :2], segments[:, 2:]
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 1e-6
    p, q, d, length = p[ok], q[ok], d[ok], length[ok]
    # only segments over the roof: most of their length inside the footprint
    near = footprint.buffer(cfg.merge_offset_m)
    inside = np.array([shapely.LineString([a, b]).intersection(near).length for a, b in zip(p, q)])
    keep = inside >= 0.5 * length
    p, q, d, length = p[keep], q[keep], d[keep], length[keep]
    if not len(p):
        return []
    ang = np.arctan2(d[:, 1], d[:, 0]) % math.pi
    tol = math.radians(cfg.direction_deg)
    dirs = dominant_directions(ang, length, tol, theta)
    out: list[Line] = []
    assigned = np.full(len(p), -1)
    for k, a in enumerate(dirs):
        free = (assigned < 0) & (_angle_diff(ang, a) < tol)
        assigned[free] = k
    for k, a in enumerate(dirs):
        sel = np.flatnonzero(assigned == k)
        if not len(sel):
            continue
        u_dir = np.array([math.cos(a), math.sin(a)])
        n_dir = np.array([-u_dir[1], u_dir[0]])
        mid = (p[sel] + q[sel]) / 2
        v = mid @ n_dir
        u0 = np.minimum(p[sel] @ u_dir, q[sel] @ u_dir)
        u1 = np.maximum(p[sel] @ u_dir, q[sel] @ u_dir)
        w = length[sel]
        order = np.argsort(v)
        groups: list[list[int]] = []
        for i in order:      # close parallel lines: one offset (length-weighted) per group
            if groups and abs(v[i] - np.average(v[groups[-1]], weights=w[groups[-1]])) < cfg.merge_offset_m:
                groups[-1].append(i)
            else:
                groups.append([i])
        for g in groups:
            g = np.asarray(g)
            vv = float(np.average(v[g], weights=w[g]))
            runs = []
            for i in g[np.argsort(u0[g])]:          # collinear pieces: gaps up to gap_m bridged
                if runs and u0[i] <= runs[-1][1] + cfg.gap_m:
                    runs[-1][1] = max(runs[-1][1], u1[i])
                else:
                    runs.append([u0[i], u1[i]])
            for a0, a1 in runs:
                if a1 - a0 < cfg.min_line_m:
                    continue
                s0, s1 = a0 * u_dir + vv * n_dir, a1 * u_dir + vv * n_dir
                samples = [shapely.Point(s0 + t * (s1 - s0)) for t in np.linspace(0, 1, 7)]
                if max(footprint.exterior.distance(s) for s in samples) < cfg.outline_m:
                    continue                          # the outline itself: the footprint has it
                out.append(Line((s0 + s1) / 2, u_dir.copy(), float(a1 - a0)))
    return out


def cells_from_lines(footprint, lines: list[Line]) -> list:
    """The refined lines extended across the footprint and intersected: cells tiling it."""
    return arrangement(footprint, [Edge(-1, -1, "line", ln.point, ln.direction, 0) for ln in lines])


def lines_model(bid: str, fp, z_base: float, pts: np.ndarray, image: np.ndarray, grid, cfg: StepConfig):
    """Model A for one building: orthophoto lines -> cells -> mode heights -> blocks -> LoD1.3."""
    import shapely

    theta = dominant_orientation(np.asarray(fp.exterior.coords))
    lines = refine_lines(detect_segments(image, grid, fp, cfg.crop_margin_m), fp, theta, cfg)
    cells = cells_from_lines(fp, lines)
    if not cells:
        cells = [fp]
    samples = []
    for c in cells:
        inside = shapely.contains_xy(c, pts[:, 0], pts[:, 1])
        samples.append(grid_max(pts[inside], cfg.cell_m))
    stat = (lambda s: mode_height(s, cfg.height_bin_m)) if cfg.cell_height == "mode" else np.median
    labels, heights = merge_blocks(cells, np.arange(len(cells)), samples, stat, cfg)
    m = stepped_solid(bid, fp, z_base, cells, labels, heights, pts, "lines")
    if m.solid is not None:
        m.note += f", {len(lines)} roof line(s)"
    return m
