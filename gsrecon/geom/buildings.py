"""The building stage: a cloud (plus an optional tree mask) to one record per building candidate.

``boxes`` (LoD1.2): ground filter, noise, tree mask / VDVI, height above the DTM, DBSCAN candidates,
regularised footprints, one prism per building from the lowest DTM height under its footprint to the
median height of its points. ``lod22``: the same candidates; the roof planes (region growing + RANSAC)
partition the footprint into one region per plane (``geom.roofs``: ridges, hips and valleys where
neighbouring planes meet, steps where they do not) and the solid is built over that partition — any
footprint, convex or not. A model that is not a valid solid or lies farther than ``max_roof_rmse_m``
from its points falls back to the box, and the record says why (``lod`` and ``note`` attributes).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from gsrecon.core.errors import ConfigError, InputDataError, check_cloud
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.cityjson import BuildingSolid, check_solid
from gsrecon.geom import candidates as C
from gsrecon.geom import raster as R
from gsrecon.geom.footprint import prism, regularize
from gsrecon.geom.roofs import PartitionConfig
from gsrecon.geom.roofplanes import RoofPlaneConfig, grow_roof_planes
from gsrecon.geom.stepped import StepConfig
from gsrecon.geom.ground import GroundConfig, ground_filter

METHODS = ("boxes", "lines", "planes", "lod22")
LODS = {"1.2": "boxes", "1.3": "planes", "2.2": "lod22"}   # the default method of each --lod


@dataclasses.dataclass(frozen=True)
class BuildingsConfig:
    method: str = "lod22"              # lod22 falls back to boxes building by building, saying why
    ground: GroundConfig = dataclasses.field(default_factory=GroundConfig)
    noise: C.NoiseConfig = dataclasses.field(default_factory=C.NoiseConfig)
    candidates: C.CandidateConfig = dataclasses.field(default_factory=C.CandidateConfig)
    vdvi_threshold: float = 0.05       # points with a green/blue/red VDVI above it are dropped (colour clouds)
    use_vdvi: bool = False             # off by default: green roofs are green too; the tree mask is the tool
    regularize_tolerance_m: float = 0.5
    regularize_angle_deg: float = 15.0
    roofplanes: RoofPlaneConfig = dataclasses.field(default_factory=RoofPlaneConfig)
    min_plane_area_m2: float = 6.0     # lod22: smaller roof patches (chimneys, dormers) are not roof planes
    max_roof_rmse_m: float = 0.3       # lod22: a model farther (RMSE, residuals capped at 1 m) falls back to a
                                       # box, unless it is within half the box's own RMSE
    chimney_min_points: int = 3         # lod22: points above the roof that make a chimney (0 = no chimneys)
    chimney_min_height_m: float = 0.5
    chimney_min_side_m: float = 0.3
    chimney_max_side_m: float = 2.0
    coplanar_deg: float = 5.0          # lod22: a smaller patch this parallel to a plane, and on it, joins it
    min_plane_width_m: float = 1.0     # lod22: narrower planes (ridge/valley strips) are not roof faces
    thin_cell_m: float = 0.2           # lod22: denser clouds thinned to one point per cell this size (0: off)
    plane_penalty_m: float = 0.003     # lod22 model choice: each plane must lower the mean residual this much
    small_plane_area_m2: float = 3.0   # lod22: also tried with planes down to this size; the closer valid model wins
    partition: PartitionConfig = dataclasses.field(default_factory=PartitionConfig)
    stepped: StepConfig = dataclasses.field(default_factory=StepConfig)   # lines and planes (LoD1.3)

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"buildings.method {self.method!r} is not a method; available: {', '.join(METHODS)}")


@dataclasses.dataclass
class BuildingRecord:
    id: str
    status: str                       # "ok" or why there is no model
    n_points: int
    solid: BuildingSolid | None
    footprint: object | None          # shapely Polygon of the model (or of the cluster when no model)
    height_m: float | None            # model roof above model base
    z_base: float | None
    z_roof: float | None
    rmse_m: float | None              # roof points to the model's roof
    coverage: float | None            # share of the footprint's 1 m cells holding points
    problems: list[str] = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return {"id": self.id, "status": self.status, "n_points": self.n_points, "height_m": self.height_m,
                "z_base": self.z_base, "z_roof": self.z_roof, "rmse_m": self.rmse_m, "coverage": self.coverage,
                "footprint_area_m2": float(self.footprint.area) if self.footprint is not None else None,
                "valid": self.solid is not None and not self.problems, "problems": self.problems}


@dataclasses.dataclass
class BuildingsResult:
    records: list[BuildingRecord]
    ground_share: float
    removed: dict
    seconds: dict

    @property
    def models(self) -> list[BuildingRecord]:
        return [r for r in self.records if r.solid is not None]


def _coverage(poly, xy: np.ndarray, cell: float = 1.0) -> float:
    import shapely

    xmin, ymin, xmax, ymax = poly.bounds
    grid = RasterGrid.covering(xmin, ymin, xmax, ymax, cell)
    cx, cy = grid.centres()
    inside = shapely.contains_xy(poly, cx.ravel(), cy.ravel())
    if not inside.any():
        return 0.0
    counts = R.cell_count(grid, xy).ravel()
    return float((counts[inside] > 0).mean())


def reconstruct(xyz: np.ndarray, cfg: BuildingsConfig = BuildingsConfig(), *, rgb: np.ndarray | None = None,
                tree_mask: np.ndarray | None = None, mask_grid: RasterGrid | None = None,
                ortho: np.ndarray | None = None, ortho_grid: RasterGrid | None = None) -> BuildingsResult:
    """Building records from a metric cloud ``xyz`` ([N, 3], z up); ``ortho`` (an orthophoto in the same
    frame, with its grid) is what the ``lines`` method reads its roof lines from."""
    xyz = check_cloud("input", xyz, 10, "building reconstruction")
    if cfg.method == "lines" and (ortho is None or ortho_grid is None):
        raise InputDataError("method 'lines' reads roof lines from an orthophoto: none was given (--ortho)")
    ext = np.ptp(xyz, axis=0)
    if max(ext[0], ext[1]) < 5.0 or (np.abs(xyz[:, :2]).max() <= 180 and max(ext[0], ext[1]) < 1.0):
        raise InputDataError(f"the cloud spans {ext[0]:.4g} x {ext[1]:.4g} units: it looks like degrees or a "
                             f"non-metric frame; gsrecon needs a projected frame in metres")
    secs = {}
    t = time.perf_counter()
    g = ground_filter(xyz, cfg.ground)
    secs["ground"] = time.perf_counter() - t
    t = time.perf_counter()
    noise = C.hisa_outliers(xyz[:, 2], cfg.noise.bin_m, cfg.noise.min_fraction) | g.low_noise
    noise |= C.statistical_outliers(xyz, cfg.noise.sor_neighbors, cfg.noise.sor_std_ratio)
    veg = np.zeros(len(xyz), dtype=bool)
    if tree_mask is not None:
        if mask_grid is None:
            raise InputDataError("a tree mask needs its raster grid")
        xmin, ymin, xmax, ymax = mask_grid.bounds
        inside = ((xyz[:, 0] >= xmin) & (xyz[:, 0] <= xmax) & (xyz[:, 1] >= ymin) & (xyz[:, 1] <= ymax))
        if not inside.any():
            raise InputDataError("the tree mask does not overlap the cloud (check both are in the same frame)")
        veg |= C.on_mask(xyz[:, :2], tree_mask, mask_grid)
    if cfg.use_vdvi and rgb is not None:
        v = C.vdvi(rgb)
        veg |= (v["green"] > cfg.vdvi_threshold) | (v["blue"] > cfg.vdvi_threshold) | (v["red"] > cfg.vdvi_threshold)
    dtm = R.fill_smooth(g.dtm)
    h = C.height_above(xyz, dtm, g.grid)
    h_masked = np.where(g.ground | noise | veg, -np.inf, h)
    cands = C.cluster_candidates(xyz, h_masked, cfg.candidates)
    secs["candidates"] = time.perf_counter() - t

    t = time.perf_counter()
    records = []
    for c in cands:
        n = len(c.index)

        def no_model(status, footprint):
            records.append(BuildingRecord(c.id, status, n, None, footprint, None, None, None, None, None))

        if not c.ok:
            no_model(c.status, c.footprint)
            continue
        try:
            fp = regularize(c.footprint, cfg.regularize_tolerance_m, cfg.regularize_angle_deg)
        except InputDataError as e:
            no_model(f"no footprint ({e})", c.footprint)
            continue
        ring = np.asarray(fp.exterior.coords)
        inner = xyz[c.index, :2]
        z_base = float(min(R.sample_bilinear(dtm, g.grid, ring).min(), R.sample_bilinear(dtm, g.grid, inner).min()))
        zr = xyz[c.index, 2]
        z_roof = float(np.median(zr))
        m = _model(c.id, fp, z_base, xyz[c.index], cfg, ortho, ortho_grid)
        solid, note, rmse = m.solid, m.note, m.rmse_m
        if solid is None:
            try:
                solid = prism(c.id, fp, z_base, z_roof)
            except InputDataError as e:
                no_model(str(e), fp)
                continue
            rmse = float(np.sqrt(np.mean((zr - z_roof) ** 2)))
        else:
            z_roof = float(solid.vertices[:, 2].max())
        problems = check_solid(solid)
        cov = _coverage(fp, inner)
        n_roof = solid.semantics.count("RoofSurface")
        solid.attributes.update({"measuredHeight": round(z_roof - z_base, 3),
                                 "roofType": {"1.2": "flat (LoD1.2)", "1.3": f"stepped ({n_roof} blocks)"}.get(
                                     solid.lod, f"planes ({n_roof})"),
                                 "roofPlanes": n_roof, "rmse_m": round(rmse, 3), "status": "ok", "lod": solid.lod,
                                 "coverage": round(cov, 3), "method": cfg.method, "note": note})
        records.append(BuildingRecord(c.id, "ok" if not problems else "invalid solid", n, solid, fp,
                                      z_roof - z_base, z_base, z_roof, rmse, cov, problems))
    secs["models"] = time.perf_counter() - t
    return BuildingsResult(records, float(g.ground.mean()),
                           {"ground": int(g.ground.sum()), "noise": int(noise.sum()), "vegetation": int(veg.sum())},
                           secs)


def _model(bid: str, fp, z_base: float, pts: np.ndarray, cfg: BuildingsConfig, ortho, ortho_grid) -> "RoofModel":
    """The method's model of one building (``solid`` None: the caller builds the LoD1.2 box)."""
    from gsrecon.geom import stepped

    if cfg.method == "lod22":
        return lod22_solid(bid, fp, z_base, pts, cfg)
    if cfg.method == "planes":
        return stepped.planes_model(bid, fp, z_base, thin_xy(pts, cfg.thin_cell_m), cfg.stepped, cfg.roofplanes)
    if cfg.method == "lines":
        return stepped.lines_model(bid, fp, z_base, thin_xy(pts, cfg.thin_cell_m), ortho, ortho_grid, cfg.stepped)
    return RoofModel(None, "")


@dataclasses.dataclass
class RoofModel:
    """A LoD2.2 attempt for one building: the solid (None when it failed), why, and what it stands on."""

    solid: BuildingSolid | None
    note: str
    rmse_m: float | None = None
    partition: object | None = None              # geom.roofs.RoofPartition
    planes: list = dataclasses.field(default_factory=list)   # (normal, d) of the planes it was built from
    fit_m: float | None = None                   # mean min(|z - model|, 1 m) over every point over the model
    mesh: tuple | None = None                    # (vertices, triangles) of the solid
    residual: np.ndarray | None = None           # z - model roof per point (NaN off the model)
    chimneys: int = 0


def checked_solid(bid: str, part, planes: list, z_base: float, lod: str = "2.2", min_height_m: float = 0.5):
    """The solid over a roof partition, checked: (solid, mesh, "") or (None, None, why not)."""
    from gsrecon.geom.footprint import solid_from_mesh
    from gsrecon.geom.roofs import partition_mesh

    try:
        mesh = partition_mesh(part, planes, z_base, min_height_m)
        solid = solid_from_mesh(bid, *mesh, lod=lod)
    except (InputDataError, ValueError) as e:
        return None, None, f"did not make a solid ({e})"
    problems = check_solid(solid)
    if problems:
        return None, None, f"did not make a valid solid ({'; '.join(problems)})"
    return solid, mesh, ""


def _partition_solid(bid: str, fp, z_base: float, pts: np.ndarray, planes: list, cfg: BuildingsConfig) -> RoofModel:
    """LoD2.2 from the planes' partition of the footprint (``geom.roofs``)."""
    from gsrecon.geom.roofs import partition_roof, plane_z

    labels = np.full(len(pts), -1, dtype=np.int64)
    for k, p in enumerate(planes):
        labels[p.index] = k
    pl = [(p.normal, p.d) for p in planes]
    try:
        part = partition_roof(fp, pl, pts, labels, cfg.partition)
    except (InputDataError, ValueError) as e:
        return RoofModel(None, f"roof planes did not make a solid ({e}): LoD1.2 box")
    solid, mesh, why = checked_solid(bid, part, pl, z_base)
    if solid is None:
        return RoofModel(None, f"roof planes {why}: LoD1.2 box")
    k = part.plane_of(pts[:, :2])
    over = k >= 0
    if not (over & (labels >= 0)).any():
        return RoofModel(None, "no roof point over the model: LoD1.2 box")
    resid = np.full(len(pts), np.nan)
    for kk in np.unique(k[over]):
        sel = k == kk
        resid[sel] = pts[sel, 2] - plane_z(*pl[kk], pts[sel, :2])
    ok = over & (labels >= 0)
    rmse = float(np.sqrt(np.mean(resid[ok] ** 2)))
    # the check uses residuals capped at 1 m: a step put 0.1 m off leaves a sliver of points 3 m off,
    # which would dominate a plain RMSE although the model is right; a wrong model misses many points
    capped = float(np.sqrt(np.mean(np.minimum(np.abs(resid[ok]), 1.0) ** 2)))
    # ... and the box it would replace is the yardstick: a noisy stepped roof may sit 0.3 m off its
    # points and still be far closer than one flat top
    z_box = float(np.median(pts[ok, 2]))
    box = float(np.sqrt(np.mean(np.minimum(np.abs(pts[ok, 2] - z_box), 1.0) ** 2)))
    if capped > cfg.max_roof_rmse_m and capped > 0.5 * box:
        return RoofModel(None, f"roof model {capped:.2f} m RMSE (residuals capped at 1 m) from its points, the "
                               f"box {box:.2f} m: LoD1.2 box")
    # every point over the model, not only those of its own planes: a model that leaves a face out
    # must not look better for it
    fit = float(np.mean(np.minimum(np.abs(resid[over]), 1.0)))
    n_steps = sum(e.kind == "step" for e in part.edges)
    return RoofModel(solid, f"LoD2.2 from {len(part.regions)} of {len(planes)} roof planes ({part.n_cells} cells, "
                            f"{n_steps} steps)", rmse, part, pl, fit, mesh, resid)


def _plane_width(xyz: np.ndarray, normal: np.ndarray) -> float:
    """Width of a plane's points across their long axis, in the plane (sqrt(12) x the minor std):
    strips along a ridge or a valley that RANSAC joins into a plane are narrow; roof faces are not."""
    c = xyz - xyz.mean(axis=0)
    c = c - np.outer(c @ normal, normal)
    sv = np.linalg.svd(c, compute_uv=False)
    return float(np.sqrt(12.0) * sv[1] / np.sqrt(max(len(xyz), 1)))


def _drop_strips(found: list, pts: np.ndarray, cfg: BuildingsConfig) -> list:
    """The planes without the strips along ridges and valleys that RANSAC joins into a plane: narrower
    than ``min_plane_width_m`` *and* with most of their points on the wider planes. A narrow roof of its
    own (a low part between two high wings) keeps its plane."""
    wide = [p for p in found if _plane_width(pts[p.index], p.normal) >= cfg.min_plane_width_m]
    out = []
    for p in found:
        if any(p is w for w in wide):
            out.append(p)
            continue
        q = pts[p.index]
        on_wide = np.zeros(len(q), dtype=bool)
        for w in wide:
            on_wide |= np.abs(q @ w.normal + w.d) <= cfg.roofplanes.distance_m
        if on_wide.mean() < 0.5:
            out.append(p)
    return out


# two patches are one plane when this share of their points lies close to the plane fitted to both
# (10 cm noise on one plane: 0.87 within 0.15 m; a 0.3 m step: 0.5; a 0.2 m step: 0.69)
_COPLANAR_SHARE = 0.8
_COPLANAR_SIGMAS = 2.5        # ... within this many times the patches' RMSE (at most the plane tolerance)


def _merge_coplanar(found: list, pts: np.ndarray, spacing: float, min_area: float, cfg: BuildingsConfig,
                    merge: bool = True) -> list:
    """One plane per roof plane: patches lying on a larger plane (normal within ``coplanar_deg``, median
    distance within ``roofplanes.distance_m``) join it — a plane the building splits into disjoint faces
    (a wing's gable end crossing the main roof, a main roof split by a higher wing) is one plane, not
    several with steps between them. What remains under ``min_area`` (m² of roof face, from the point
    count and the slope) is dropped. Merged planes are refitted. ``merge=False``: only the area filter."""
    from gsrecon.geom.roofplanes import RoofPlane, fit_plane

    def area(idx, normal):   # the face's own area: n x spacing² in plan, stretched by the slope
        return len(idx) * spacing ** 2 / max(abs(float(normal[2])), 0.2)

    cos_lim = np.cos(np.radians(cfg.coplanar_deg))

    def one_plane(p, q) -> bool:
        """q lies on p, or one plane explains both about as well as each its own (in a noisy cloud
        RANSAC's inlier slab splits one flat roof into two patches tilted a degree or two apart)."""
        if float(np.median(np.abs(pts[q.index] @ p.normal + p.d))) <= cfg.roofplanes.distance_m:
            return True
        idx = np.concatenate([p.index, q.index])
        n, d, _ = fit_plane(pts[idx])
        # the tolerance follows the patches' own scatter: in a clean cloud a crease between two planes
        # a few degrees apart must not pass for noise
        tol = min(cfg.roofplanes.distance_m, _COPLANAR_SIGMAS * max(p.rmse_m, q.rmse_m))
        return float(np.mean(np.abs(pts[idx] @ n + d) <= tol)) >= _COPLANAR_SHARE

    groups: list[list] = []          # [plane, [index arrays]]
    for q in sorted(found, key=lambda p: -len(p.index)):
        for g in (groups if merge else []):
            p = g[0]
            if float(p.normal @ q.normal) >= cos_lim and one_plane(p, q):
                g[1].append(q.index)
                break
        else:
            groups.append([q, [q.index]])
    out = []
    for p, parts in groups:
        idx = np.concatenate(parts)
        if len(parts) > 1:
            n, d, rmse = fit_plane(pts[idx])
            p = RoofPlane(n, d, idx, rmse)
        if area(idx, p.normal) >= min_area:
            out.append(p)
    return out


def thin_xy(pts: np.ndarray, cell_m: float) -> np.ndarray:
    """One point (the first) per ``cell_m`` square in xy: a dense image-based cloud (hundreds of points
    per m²) thinned to lidar density before the roof modelling, whose neighbour searches grow with it.
    ``cell_m`` 0 keeps every point."""
    if not cell_m:
        return pts
    key = np.floor(pts[:, :2] / cell_m).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return pts if len(first) > 0.8 * len(pts) else pts[np.sort(first)]


def _score(m: RoofModel, cfg: BuildingsConfig) -> float:
    """Model choice: the mean capped residual over every point, plus ``plane_penalty_m`` per plane used —
    a plane has to explain points, not noise, to be worth its face."""
    return m.fit_m + cfg.plane_penalty_m * len(m.partition.regions)


def lod22_solid(bid: str, fp, z_base: float, pts: np.ndarray, cfg: BuildingsConfig) -> RoofModel:
    """LoD2.2 of one building (its footprint ``fp``, base height and points): the roof planes' partition
    of the footprint (``geom.roofs``), tried with the coplanar-merged planes down to
    ``small_plane_area_m2``, with those of at least ``min_plane_area_m2``, and with the unmerged patches
    down to ``small_plane_area_m2``; the valid model closer to all the building's points over it
    (``fit_m``) is kept, then its chimneys are added."""
    from gsrecon.geom.ground import point_spacing

    pts = thin_xy(pts, cfg.thin_cell_m)
    spacing = point_spacing(pts)
    found = grow_roof_planes(pts, cfg.roofplanes, spacing_m=spacing)
    best, notes = None, []
    wide = _drop_strips(found, pts, cfg)
    for area, merge in [(a, True) for a in sorted({cfg.small_plane_area_m2, cfg.min_plane_area_m2})] + \
            [(cfg.small_plane_area_m2, False)]:
        planes = _merge_coplanar(wide, pts, spacing, area, cfg, merge=merge)
        if not planes:
            continue
        m = _partition_solid(bid, fp, z_base, pts, planes, cfg)
        if m.solid is None:
            notes.append(m.note)
        elif best is None or _score(m, cfg) < _score(best, cfg):
            best = m
    if best is not None:
        return add_chimneys(bid, best, pts, fp, cfg) if cfg.chimney_min_points else best
    return RoofModel(None, notes[-1] if notes else "no roof plane found: LoD1.2 box")


def chimney_boxes(pts: np.ndarray, residual: np.ndarray, theta: float, cfg: BuildingsConfig) -> list[tuple]:
    """Chimneys as (footprint polygon, top z): compact clusters of points standing more than
    ``chimney_min_height_m`` above the roof model, at one height. Each top is a square-ish box aligned with
    the building: per axis the mid-range of its points, the size their range x (n + 1) / (n - 1) (the
    unbiased bounds of n uniform samples), at least ``chimney_min_side_m``."""
    import shapely
    from sklearn.cluster import DBSCAN

    hi = np.flatnonzero(np.nan_to_num(residual, nan=-np.inf) > cfg.chimney_min_height_m)
    if len(hi) < cfg.chimney_min_points:
        return []
    lab = DBSCAN(eps=1.0, min_samples=cfg.chimney_min_points).fit_predict(pts[hi, :2])
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    out = []
    for k in np.unique(lab[lab >= 0]):
        p = pts[hi[lab == k]]
        top = float(np.median(p[:, 2]))
        p = p[np.abs(p[:, 2] - top) <= 0.15]   # the top's points (those on its sides are not uniform)
        n = len(p)
        if n < cfg.chimney_min_points:
            continue
        uv = p[:, :2] @ R                      # building-aligned coordinates
        lo, up = uv.min(axis=0), uv.max(axis=0)
        if (up - lo).max() > cfg.chimney_max_side_m:
            continue
        size = np.maximum((up - lo) * (n + 1) / (n - 1), cfg.chimney_min_side_m)
        mid = (lo + up) / 2
        corners = np.array([mid + np.array([a, b]) * size / 2 for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        out.append((shapely.Polygon(corners @ R.T), top))
    return out


def _ring_samples(poly, step: float = 0.25) -> np.ndarray:
    ring = poly.exterior
    return np.array([ring.interpolate(d).coords[0] for d in np.arange(0.0, ring.length, step)])


def add_chimneys(bid: str, model: RoofModel, pts: np.ndarray, fp, cfg: BuildingsConfig) -> RoofModel:
    """The model with its chimney boxes unioned in (manifold3d); a chimney that would break the solid is
    left out."""
    import manifold3d
    import shapely

    from gsrecon.geom.footprint import dominant_orientation, solid_from_manifold
    from gsrecon.geom.roofs import plane_z

    boxes = chimney_boxes(pts, model.residual, dominant_orientation(np.asarray(fp.exterior.coords)), cfg)
    if not boxes:
        return model
    v, t = model.mesh
    solid_m = manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.ascontiguousarray(v, dtype=np.float64),
                                                    tri_verts=np.ascontiguousarray(t, dtype=np.uint32)))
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
        roof = min(float(plane_z(*model.planes[kk], ring[i:i + 1])[0]) for i, kk in enumerate(k))
        # a chimney stands above every roof around it; points above their own cell only (a step put a
        # little off, a mislabelled cell) are not one
        around = _ring_samples(poly.buffer(0.5, join_style="mitre"))
        ka = model.partition.plane_of(around)
        near_roof = max((float(plane_z(*model.planes[kk], around[i:i + 1])[0]) for i, kk in enumerate(ka) if kk >= 0),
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


def _join_rings(rings: list[list[int]]) -> list[int]:
    """One ring through rings that share vertices, joined at a shared vertex each (a figure of eight where
    two pieces of one plane touch at a point, as the ground truth's faces are)."""
    out, rest = list(rings[0]), [list(r) for r in rings[1:]]
    while rest:
        for k, r in enumerate(rest):
            shared = set(out) & set(r)
            if shared:
                v = min(shared)
                i, j = out.index(v), r.index(v)
                out = out[i:] + out[:i] + r[j:] + r[:j]
                rest.pop(k)
                break
        else:
            raise ValueError("rings share no vertex")
    return out


def roof_planes_of(solid: BuildingSolid, building_id: str, n_points: int) -> list[dict]:
    """The roof planes of a solid in the ``planes.json`` format: its roof faces, where pieces of one plane
    touch at a vertex (two halves of a main roof split by a wing's ridge end) joined into one plane, as
    the ground truth has them."""
    from gsrecon.core.io.cityjson import face_normal, triangulate_face

    V = solid.vertices
    faces = []
    for f, sem in zip(solid.faces, solid.semantics):
        if sem == "RoofSurface":
            n = face_normal(V[f[0]])
            area = sum(0.5 * float(np.linalg.norm(np.cross(V[b] - V[a], V[c] - V[a])))
                       for a, b, c in triangulate_face(V, f))
            faces.append((f[0], n, float(-(n @ V[f[0]].mean(axis=0))), area))
    parent = list(range(len(faces)))

    def root(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(faces)):
        for j in range(i + 1, len(faces)):
            (ri, ni, di, _), (rj, nj, dj, _) = faces[i], faces[j]
            if float(ni @ nj) > 1 - 1e-6 and abs(di - dj) < 1e-3 and set(ri) & set(rj):
                parent[root(j)] = root(i)
    out = []
    for g in sorted({root(i) for i in range(len(faces))}):
        members = [faces[i] for i in range(len(faces)) if root(i) == g]
        ring = _join_rings([m[0] for m in members])
        n = members[0][1]
        out.append({"building_id": building_id, "normal": [float(x) for x in n], "d": members[0][2],
                    "polygon": [[float(x) for x in V[v]] for v in ring],
                    "area_m2": round(sum(m[3] for m in members), 4), "n_points": n_points})
    return out


def planes_json(result: BuildingsResult) -> dict:
    """The roof planes of the models in the ground truth's ``planes.json`` format."""
    planes = []
    for r in result.models:
        if r.solid.lod != "1.2":
            planes += roof_planes_of(r.solid, r.id, r.n_points)
            continue
        ring = np.asarray(r.footprint.exterior.coords)[:-1]
        planes.append({"building_id": r.id, "normal": [0.0, 0.0, 1.0], "d": -r.z_roof,
                       "polygon": [[float(x), float(y), r.z_roof] for x, y in ring],
                       "area_m2": round(float(r.footprint.area), 4), "n_points": r.n_points})
    return {"planes": planes}


def write_buildings(out_dir, result: BuildingsResult, *, source: str = "", config: BuildingsConfig | None = None,
                    ortho: np.ndarray | None = None, ortho_grid: RasterGrid | None = None) -> dict:
    """``buildings.city.json``, ``buildings.obj``, ``buildings.stl``, ``footprints.geojson``,
    ``planes.json`` and ``report.json`` in ``out_dir`` (each written whole or not at all); with an
    orthophoto, ``crops/ID.tif`` — each building's crop (footprint + 1 m), georeferenced."""
    import pathlib

    import shapely
    import trimesh

    from gsrecon.core.config import to_dict
    from gsrecon.core.io import write_json
    from gsrecon.core.io.atomic import atomic_path
    from gsrecon.core.io.cityjson import solid_to_trimesh, write_cityjson

    out = pathlib.Path(out_dir)
    models = result.models
    write_cityjson(out / "buildings.city.json", [r.solid for r in models],
                   metadata={"title": "gsrecon buildings", "source": source})
    meshes = [solid_to_trimesh(r.solid) for r in models]
    mesh = trimesh.util.concatenate(meshes) if meshes else trimesh.Trimesh()
    for ext in ("obj", "stl"):
        with atomic_path(out / f"buildings.{ext}") as tmp:
            mesh.export(str(tmp), file_type=ext)
    features = [{"type": "Feature", "properties": r.to_json(),
                 "geometry": shapely.geometry.mapping(r.footprint) if r.footprint is not None else None}
                for r in result.records]
    write_json(out / "footprints.geojson", {"type": "FeatureCollection", "features": features})
    write_json(out / "planes.json", planes_json(result))
    crops = 0
    if ortho is not None and ortho_grid is not None:
        from gsrecon.core.io.rasters import write_geotiff

        for r in result.records:
            cropped = C.ortho_crop(ortho, ortho_grid, r.footprint) if r.footprint is not None else None
            if cropped is not None:
                write_geotiff(out / "crops" / f"{r.id}.tif", *cropped)
                crops += 1
    report = {"source": source, "crops": crops, "buildings": len(result.records), "models": len(models),
              "valid": sum(1 for r in models if not r.problems), "ground_share": result.ground_share,
              "removed": result.removed, "seconds": result.seconds, "records": [r.to_json() for r in result.records],
              "config": to_dict(config) if config else None}
    write_json(out / "report.json", report)
    return report
