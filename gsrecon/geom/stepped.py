"""Stepped block models (LoD1.3): the two papers' roof models, one building at a time.

Both cut the footprint into cells, give each cell a height from the points over it, merge neighbouring
cells of similar height into blocks and extrude each block to its height — flat roofs, walls at the
steps (``roofmesh.partition_mesh`` with horizontal planes builds the solid, so it is closed and
T-junction free the same way the LoD2.2 solids are).

**Model A, ``lines``**: :mod:`gsrecon.geom.rooflines`.

**Model B, ``planes``** (gaussian-splatting-buildings-cfd §2.3.2–2.3.3): HISA roof intervals (z
histogram in ``interval_m`` bins; intervals holding less than ``interval_min_fraction`` of the
building's points are walls and clutter); RANSAC planes in them, split by DBSCAN, and only clusters at
least ``min_density_ratio`` times as dense as the building kept (real planes are dense); each plane's
points rasterised on a grid turned to the building's axes, holes and edge defects closed by dilation
then erosion, the longest boundary traced (on a binary mask the border Canny marks is the mask's own
border, so it is traced directly), simplified by Ramer–Douglas–Peucker and regularised
(``footprint.regularize``: dominant orientation, right angles, collinear runs merged), grown by half a
point spacing. The footprint is cut by the plane outlines; each cell takes the highest plane over it (an
upper roof hides the lower one's edge from an airborne sensor), gaps between outlines are shared along
their Voronoi boundary, and each block stands at its plane's median height — the prisms "extruded to the
corresponding height" (the paper's LoD2/"LoD2.5" stepped form).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gsrecon.core.errors import ConfigError, InputDataError
from gsrecon.geom.footprint import dominant_orientation, regularize
from gsrecon.geom.model import RoofModel, capped_fit, checked_solid, rmse
from gsrecon.geom.raster import height_bins, point_spacing
from gsrecon.geom.roofplanes import RoofPlaneConfig, extract_roof_planes
from gsrecon.geom.roofs import RoofPartition

UP = np.array([0.0, 0.0, 1.0])
_GRID_M = 0.01       # plane outlines and the footprint are noded on this grid


@dataclasses.dataclass(frozen=True)
class StepConfig:
    # both models
    merge_height_m: float = 0.5        # neighbouring cells closer in height than this are one block
    min_block_m2: float = 2.0          # a smaller block joins the neighbour it shares most boundary with
    min_cell_samples: int = 3          # a cell with fewer height samples takes its neighbour's height
    height_bin_m: float = 0.25         # mode of a cell's heights: histogram bin
    # model A (lines, orthophoto)
    crop_margin_m: float = 1.0         # the orthophoto crop around the footprint
    min_line_m: float = 1.5            # shorter refined lines are dropped
    direction_deg: float = 8.0         # segments this close in direction are one orientation
    merge_offset_m: float = 0.4        # parallel lines this close across are one line
    gap_m: float = 2.0                 # collinear segments this far apart are bridged
    outline_m: float = 0.6             # a line this close to the footprint outline all along is the outline
    cell_m: float = 0.5                # the max-z grid inside each cell
    cell_height: str = "median"        # of the grid heights: "median", or "mode" (the paper's: worse on slopes)
    # model B (planes, points)
    interval_m: float = 1.5            # HISA roof intervals
    interval_min_fraction: float = 0.02
    min_density_ratio: float = 0.3     # plane clusters less dense than this x the building's are not planes
    mask_spacings: float = 0.5         # plane mask pixel, in point spacings (fine: the outline's accuracy)
    close_spacings: float = 2.0        # dilation/erosion radius, in point spacings (closes the gaps between points)
    rdp_m: float = 0.3                 # Ramer-Douglas-Peucker tolerance (also the regularisation tolerance)
    angle_deg: float = 15.0            # regularisation: edges this close to the dominant axes are snapped

    def __post_init__(self):
        if not (self.merge_height_m >= 0 and self.cell_m > 0 and self.interval_m > 0 and self.height_bin_m > 0):
            raise ConfigError("stepped: merge_height_m must be >= 0; cell_m, interval_m and height_bin_m > 0")
        if self.cell_height not in ("mode", "median"):
            raise ConfigError(f"stepped.cell_height must be 'mode' or 'median', got {self.cell_height!r}")
        if not (0 < self.direction_deg < 45):
            raise ConfigError(f"stepped.direction_deg must lie in (0, 45), got {self.direction_deg}")


# --------------------------------------------------------------------------------------------------
# heights


def mode_height(samples: np.ndarray, bin_m: float) -> float:
    """The most frequent height: the median of the samples in the fullest ``bin_m`` bin."""
    samples = np.asarray(samples, dtype=np.float64)
    lo = float(samples.min())
    k = np.floor((samples - lo) / bin_m).astype(np.int64)
    best = int(np.argmax(np.bincount(k)))
    return float(np.median(samples[k == best]))


def grid_max(xyz: np.ndarray, cell_m: float) -> np.ndarray:
    """The highest z of the points in each occupied ``cell_m`` grid cell (eq. 2 of model A)."""
    if len(xyz) == 0:
        return np.zeros(0)
    ij = np.floor(xyz[:, :2] / cell_m).astype(np.int64)
    _, inv = np.unique(ij, axis=0, return_inverse=True)
    out = np.full(int(inv.max()) + 1, -np.inf)
    np.maximum.at(out, inv.ravel(), xyz[:, 2])
    return out


# --------------------------------------------------------------------------------------------------
# model A: lines from the orthophoto


# --------------------------------------------------------------------------------------------------
# model B: plane outlines from the points


def roof_intervals(z: np.ndarray, interval_m: float, min_count: int) -> np.ndarray:
    """HISA roof intervals: True for points in a ``interval_m`` z bin holding at least ``min_count``."""
    k, counts = height_bins(z, interval_m)
    return counts[k] >= min_count


def plane_mask_outline(xy: np.ndarray, pixel_m: float, close_px: int, theta: float = 0.0):
    """The outline (shapely Polygon, or None) of points ``xy``: rasterised on a grid turned by ``theta``
    (the building's orientation, so the mask's staircase runs along its walls), closed (dilation then
    erosion), holes filled and the longest boundary traced — every boundary pixel a vertex (the
    Ramer–Douglas–Peucker simplification is the first step of ``footprint.regularize``, which places each
    regular edge from these dense vertices)."""
    import cv2
    from shapely.geometry import Polygon

    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])          # local -> world
    centre = xy.mean(axis=0)
    xy = (xy - centre) @ rot                   # world -> local
    pad = close_px + 2
    lo = xy.min(axis=0) - pad * pixel_m
    ij = np.floor((xy - lo) / pixel_m).astype(np.int64)
    w, h = int(ij[:, 0].max()) + pad + 1, int(ij[:, 1].max()) + pad + 1
    mask = np.zeros((h, w), dtype=np.uint8)
    mask[ij[:, 1], ij[:, 0]] = 255
    if close_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    longest = max(contours, key=lambda c: cv2.arcLength(c, True)).reshape(-1, 2).astype(np.float64)
    if len(longest) < 3:
        return None
    # pixel (i, j) covers [lo + i * pixel, lo + (i + 1) * pixel): the traced border runs through pixel
    # centres of the boundary pixels, half a pixel inside the mask's edge — close enough at this scale
    poly = Polygon((lo + (longest + 0.5) * pixel_m) @ rot.T + centre)
    if not poly.is_valid:
        poly = poly.buffer(0)
    return poly if poly.area > 0 else None


def plane_outlines(pts: np.ndarray, footprint, theta: float, spacing: float, cfg: StepConfig,
                   plane_cfg=None) -> list[tuple]:
    """Model B's roof planes: (regularised outline clipped to the footprint, point indices), highest
    plane first."""
    import shapely

    plane_cfg = plane_cfg or RoofPlaneConfig()
    n = len(pts)
    in_roof = np.flatnonzero(roof_intervals(pts[:, 2], cfg.interval_m,
                                            max(plane_cfg.min_points, int(cfg.interval_min_fraction * n))))
    if len(in_roof) < plane_cfg.min_points:
        return []
    density = n / max(footprint.area, 1e-9)
    out = []
    for pl in extract_roof_planes(pts[in_roof], plane_cfg, spacing_m=spacing):
        idx = in_roof[pl.index]
        hull = shapely.MultiPoint(pts[idx, :2]).convex_hull
        if hull.area <= 0 or len(idx) / hull.area < cfg.min_density_ratio * density:
            continue
        pixel = cfg.mask_spacings * spacing
        poly = plane_mask_outline(pts[idx, :2], pixel, max(1, round(cfg.close_spacings / cfg.mask_spacings)),
                                  theta)
        if poly is None:
            continue
        try:
            poly = regularize(poly, cfg.rdp_m, cfg.angle_deg, theta=theta)
        except InputDataError:
            continue
        # the traced border runs through the outermost points; the plane's edge lies half a point
        # spacing beyond them on average
        poly = poly.buffer(spacing / 2, join_style="mitre").intersection(footprint)
        parts = [g for g in shapely.get_parts(poly) if g.geom_type == "Polygon" and g.area > 0]
        if not parts:
            continue
        out.append((max(parts, key=lambda g: g.area), idx))
    out.sort(key=lambda o: -float(np.median(pts[o[1], 2])))
    return out


def cells_from_outlines(footprint, outlines: list, sample_m: float = 0.2) -> tuple[list, np.ndarray]:
    """The footprint cut by the plane outlines; per cell the index of the first (highest) outline over
    it. The footprint left between outlines goes to the nearest one: it is cut along the Voronoi
    boundaries of the outlines (sampled every ``sample_m``), so a gap between two roofs is shared
    between them instead of following whichever touches it more."""
    import shapely

    lines = [footprint.exterior, *footprint.interiors] + [o.exterior for o, _ in outlines]
    covered = shapely.union_all([o for o, _ in outlines])
    gaps = footprint.difference(covered)
    region = None
    if len(outlines) > 1 and gaps.area > 1e-6:
        samples, owner = [], []
        for k, (o, _) in enumerate(outlines):
            ring = o.exterior
            d = np.linspace(0.0, ring.length, max(4, int(ring.length / sample_m)), endpoint=False)
            samples += [ring.interpolate(x).coords[0] for x in d]
            owner += [k] * len(d)
        # each Voronoi cell belongs to the outline of the site inside it (looked up, not assumed by order)
        sites = shapely.points(np.asarray(samples))
        cells_v = shapely.get_parts(shapely.voronoi_polygons(shapely.multipoints(sites),
                                                             extend_to=footprint.buffer(10.0)))
        pair = shapely.STRtree(sites).query(cells_v, predicate="intersects")
        cell_owner = np.full(len(cells_v), -1)
        cell_owner[pair[0]] = np.asarray(owner)[pair[1]]
        cells_v = shapely.make_valid(cells_v)
        region = [shapely.union_all(cells_v[cell_owner == k]) for k in range(len(outlines))]
        lines += [shapely.intersection(r.boundary, gaps) for r in region]
    # noded on a 1 cm grid: outlines run along the footprint's edges, and lines that nearly coincide
    # would leave nodes a hair apart (cells that do not share their vertices: no closed mesh)
    noded = shapely.unary_union(lines, grid_size=_GRID_M)
    cells = [c for c in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
             if c.area > 1e-6 and footprint.contains(c.representative_point())]
    source = np.full(len(cells), -1, dtype=np.int64)
    for i, c in enumerate(cells):
        p = c.representative_point()
        for k, (o, _) in enumerate(outlines):
            if o.contains(p):
                source[i] = k
                break
        else:
            if region is not None:
                source[i] = next((k for k, r in enumerate(region) if r.contains(p)), -1)
    return cells, source


# --------------------------------------------------------------------------------------------------
# blocks and the solid


def cell_adjacency(cells: list) -> dict:
    """{(i, j): shared boundary length} for cells sharing more than a point (i < j)."""
    import shapely

    tree = shapely.STRtree(cells)
    out = {}
    for i, c in enumerate(cells):
        for j in tree.query(c):
            j = int(j)
            if j <= i:
                continue
            shared = c.boundary.intersection(cells[j].boundary).length
            if shared > 1e-6:
                out[(i, j)] = shared
    return out


def merge_blocks(cells: list, source: np.ndarray, samples: list[np.ndarray], stat, cfg: StepConfig
                 ) -> tuple[np.ndarray, list[float]]:
    """Blocks of cells: (block index per cell, block heights). ``source[c]`` indexes ``samples`` (the
    height samples behind cell c; cells may share one), -1 or too few samples: the cell takes the
    height of the neighbour it shares most boundary with. Neighbouring blocks closer than
    ``merge_height_m`` merge, closest first; a block's height is ``stat`` of its samples; blocks under
    ``min_block_m2`` join their longest-shared neighbour."""
    adj = cell_adjacency(cells)
    n = len(cells)
    block = np.arange(n)
    srcs = [({int(s)} if s >= 0 and len(samples[s]) >= cfg.min_cell_samples else set()) for s in source]
    area = np.array([c.area for c in cells])

    def height(b):
        s = sorted(srcs[b])
        return stat(np.concatenate([samples[k] for k in s])) if s else None

    h = [height(b) for b in range(n)]
    alive = set(range(n))
    nb: dict[int, dict[int, float]] = {i: {} for i in range(n)}
    for (i, j), L in adj.items():
        nb[i][j] = nb[i].get(j, 0.0) + L
        nb[j][i] = nb[j].get(i, 0.0) + L

    def join(a, b, samples_too=True):            # b into a
        if samples_too:
            srcs[a] |= srcs[b]
        area[a] += area[b]
        block[block == b] = a
        for k, L in nb.pop(b).items():
            nb[k].pop(b, None)
            if k != a:
                nb[a][k] = nb[a].get(k, 0.0) + L
                nb[k][a] = nb[k].get(a, 0.0) + L
        alive.discard(b)
        h[a] = height(a)

    # cells without heights join the neighbour with heights they share most boundary with
    for _ in range(n):
        empty = [b for b in alive if h[b] is None and any(h[k] is not None for k in nb[b])]
        if not empty:
            break
        for b in empty:
            if b in alive and h[b] is None:
                cand = [(L, k) for k, L in nb[b].items() if h[k] is not None]
                if cand:
                    join(max(cand)[1], b)
    if any(h[b] is None for b in alive):
        raise InputDataError("stepped model: no cell of the footprint holds enough points for a height")
    while True:                # closest neighbours in height first
        best = None
        for a in alive:
            for b in nb[a]:
                dz = abs(h[a] - h[b])
                if a < b and dz < cfg.merge_height_m and (best is None or dz < best[0]):
                    best = (dz, a, b)
        if best is None:
            break
        join(best[1], best[2])
    while True:                # small blocks join the neighbour they share most boundary with
        small = [b for b in alive if area[b] < cfg.min_block_m2 and nb[b]]
        if not small:
            break
        b = min(small, key=lambda x: area[x])
        # ... keeping that neighbour's height: cells may share samples (model B: a plane's), and a
        # sliver must not bring a whole other plane's points along
        join(max((L, k) for k, L in nb[b].items())[1], b, samples_too=False)
    ids = {b: i for i, b in enumerate(sorted(alive))}
    return np.array([ids[b] for b in block]), [h[b] for b in sorted(alive)]


def stepped_solid(bid: str, fp, z_base: float, cells: list, labels: np.ndarray, heights: list[float],
                  pts: np.ndarray, method: str, min_height_m: float = 0.5):
    """The LoD1.3 solid of blocks (cells with block ``labels``, each extruded to its height) and its
    fit to the building's points, as a :class:`~gsrecon.geom.model.RoofModel`."""
    heights = [max(float(z), z_base + min_height_m) for z in heights]
    planes = [(UP, -z) for z in heights]
    part = RoofPartition(cells, np.asarray(labels), [])
    solid, mesh, why, _ = checked_solid(bid, part, planes, z_base, lod="1.3", min_height_m=min_height_m)
    if solid is None:
        return RoofModel(None, f"{method}: the blocks {why}: LoD1.2 box")
    k = part.plane_of(pts[:, :2])
    over = k >= 0
    if not over.any():
        return RoofModel(None, f"{method}: no point over the blocks: LoD1.2 box")
    resid = np.full(len(pts), np.nan)
    resid[over] = pts[over, 2] - np.asarray(heights)[k[over]]
    return RoofModel(solid, f"LoD1.3 ({method}): {len(heights)} block(s) from {len(cells)} cells",
                     rmse(resid, over), part, planes, capped_fit(resid, over), mesh, resid)


def planes_model(bid: str, fp, z_base: float, pts: np.ndarray, cfg: StepConfig, plane_cfg=None):
    """Model B for one building: HISA intervals -> RANSAC planes -> outlines -> prisms -> LoD1.3."""
    theta = dominant_orientation(np.asarray(fp.exterior.coords))
    spacing = point_spacing(pts)
    outlines = plane_outlines(pts, fp, theta, spacing, cfg, plane_cfg)
    if not outlines:
        return RoofModel(None, "planes: no roof plane found: LoD1.2 box")
    cells, source = cells_from_outlines(fp, outlines)
    samples = [pts[idx, 2] for _, idx in outlines]
    labels, heights = merge_blocks(cells, source, samples, np.median, cfg)
    m = stepped_solid(bid, fp, z_base, cells, labels, heights, pts, "planes")
    if m.solid is not None:
        m.note += f", {len(outlines)} roof plane outline(s)"
    return m
