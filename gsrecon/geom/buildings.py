"""The building stage: a cloud, its ground result (:mod:`gsrecon.geom.ground`) and an optional tree mask to
one record per building candidate.

Every method shares the candidates: noise, tree mask / VDVI and ground removed, height above the DTM,
DBSCAN clusters, regularised footprints. Then one model per building, by the method of ``method``
(:data:`METHODS`): ``boxes`` (LoD1.2), one prism from the lowest DTM height under the footprint to the
median height of its points; ``lod22`` (:mod:`gsrecon.geom.lod22`), the roof planes' partition of the
footprint made a solid, any footprint, convex or not; ``planes`` and ``lines`` (:mod:`gsrecon.geom.stepped`),
LoD1.3 stepped blocks from roof-plane outlines or orthophoto roof lines. A model that is not a valid solid
or lies too far from its points falls back to the box, and the record says why (``lod`` and ``note``
attributes). The files are written by :mod:`gsrecon.geom.buildings_io`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from typing import Callable

import numpy as np
import shapely

from gsrecon.core.cells import cell_keys, one_per_cell
from gsrecon.core.errors import ConfigError, InputDataError, check_cloud
from gsrecon.core.frames import RasterGrid
from gsrecon.core.io.cityjson import BuildingSolid, check_solid
from gsrecon.core.io.vectors import Footprints
from gsrecon.core.parallel import ParallelConfig, map_ordered, worker_pool
from gsrecon.core.runtime import num_threads
from gsrecon.geom import candidates as C, raster as R, rooflines, stepped
from gsrecon.geom.footprint import prism, regularize
from gsrecon.geom.ground import GroundResult
from gsrecon.geom.lod22 import Lod22Config, face_area, lod22_solid
from gsrecon.geom.model import RoofModel
from gsrecon.geom.raster import point_spacing
from gsrecon.geom.roofplanes import (MASKED_MIN_PLANE_M2, RoofPlaneConfig, grow_roof_planes, plane_distance,
                                    range_noise)
from gsrecon.geom.stepped import StepConfig
from gsrecon.geom.classes import BUILDING_CLASSES, VEGETATION_CLASSES, check_mode, class_use
from gsrecon.geom.vegetation import (VegetationConfig, crown_max_share_for, plane_support, point_vegetation,
                                     records_returns, roof_under_mask, rule_applies, uses_returns)


def _boxes(bid, fp, z_base, pts, cfg, ortho, ortho_grid, planes=None, crowns=False) -> RoofModel:
    return RoofModel(None, "")


def _lod22(bid, fp, z_base, pts, cfg, ortho, ortho_grid, planes=None, crowns=False) -> RoofModel:
    return lod22_solid(bid, fp, z_base, pts, cfg.lod22, cfg.roofplanes, found=planes,
                       crowns=cfg.vegetation if crowns else None)


def _planes(bid, fp, z_base, pts, cfg, ortho, ortho_grid, planes=None, crowns=False) -> RoofModel:
    return stepped.planes_model(bid, fp, z_base, pts, cfg.stepped, cfg.roofplanes)


def _lines(bid, fp, z_base, pts, cfg, ortho, ortho_grid, planes=None, crowns=False) -> RoofModel:
    return rooflines.lines_model(bid, fp, z_base, pts, ortho, ortho_grid, cfg.stepped)


# the methods: the model of one building from its footprint, base height and (thinned) points, the planes
# grow_roof_planes gives those points where the caller has them, and whether crown planes are to be left
# out (where the point rule runs); a model without a solid makes the caller build the LoD1.2 box, with the
# model's note saying why, unless the model says its points are vegetation (no model then)
METHODS: dict[str, Callable[..., RoofModel]] = {"boxes": _boxes, "lines": _lines, "planes": _planes,
                                                 "lod22": _lod22}
LODS = {"1.2": "boxes", "1.3": "planes", "2.2": "lod22"}   # the default method of each --lod
LOD_OF = {"boxes": "1.2", "lines": "1.3", "planes": "1.3", "lod22": "2.2"}


@dataclasses.dataclass(frozen=True)
class BuildingsConfig:
    method: str = "lod22"              # lod22 falls back to boxes building by building, saying why
    classes: str = "auto"              # the cloud's ASPRS classes: auto (when plausible), use, ignore
    vegetation: VegetationConfig = dataclasses.field(default_factory=VegetationConfig)  # the point rule
    noise: C.NoiseConfig = dataclasses.field(default_factory=C.NoiseConfig)
    candidates: C.CandidateConfig = dataclasses.field(default_factory=C.CandidateConfig)
    vdvi_threshold: float = 0.05       # points with a green/blue/red VDVI above it are dropped (colour clouds)
    use_vdvi: bool = False             # off by default: green roofs are green too; the tree mask is the tool
    regularize_tolerance_m: float = 0.5
    regularize_angle_deg: float = 15.0
    max_rmse_m: float = 0.5            # a model whose roof points lie farther (RMSE) is a "poor fit", not "ok"
    thin_cell_m: float = 0.2           # denser clouds thinned to one point per cell this size before modelling
                                       # (0: off)
    roofplanes: RoofPlaneConfig = dataclasses.field(default_factory=RoofPlaneConfig)   # lod22 and planes
    lod22: Lod22Config = dataclasses.field(default_factory=Lod22Config)
    stepped: StepConfig = dataclasses.field(default_factory=StepConfig)   # lines and planes (LoD1.3)
    parallel: ParallelConfig = dataclasses.field(default_factory=lambda: ParallelConfig(workers="auto"))
                                       # buildings in worker processes (auto: modelling_workers) or Ray tasks

    def __post_init__(self):
        check_mode(self.classes, "buildings.classes")
        if self.method not in METHODS:
            raise ConfigError(f"buildings.method {self.method!r} is not a method; choose from {', '.join(METHODS)}")


@dataclasses.dataclass
class BuildingRecord:
    id: str
    status: str                       # "ok"; "fallback ...", "poor fit ..." or "invalid solid" (a model
                                      # with a problem); else why there is no model
    n_points: int
    solid: BuildingSolid | None
    footprint: object | None          # shapely Polygon of the model (or of the cluster when no model)
    height_m: float | None            # model roof above model base
    z_base: float | None
    z_roof: float | None
    rmse_m: float | None              # roof points to the model's roof
    coverage: float | None            # share of the footprint's 1 m cells holding points
    problems: list[str] = dataclasses.field(default_factory=list)
    footprint_id: str | None = None   # the user's footprint this record models (--footprints)
    footprint_repair: str | None = None

    def to_json(self) -> dict:
        return {"id": self.id, "status": self.status, "n_points": self.n_points, "height_m": self.height_m,
                "z_base": self.z_base, "z_roof": self.z_roof, "rmse_m": self.rmse_m, "coverage": self.coverage,
                "footprint_area_m2": float(self.footprint.area) if self.footprint is not None else None,
                "model": self.solid is not None, "lod": self.solid.lod if self.solid is not None else None,
                "valid": self.solid is not None and not self.problems, "problems": self.problems,
                **({"footprint_id": self.footprint_id, "footprint_repair": self.footprint_repair}
                   if self.footprint_id is not None else {})}


@dataclasses.dataclass
class BuildingsResult:
    records: list[BuildingRecord]
    ground_share: float
    removed: dict
    seconds: dict
    classes: dict = dataclasses.field(default_factory=dict)   # ClassUse.to_json(): whether classes were used
    min_plane_m2: float = 0.0         # roofplanes.min_plane_m2 as used (resolve_min_plane)
    noise_m: float = 0.0              # the noise read on the points above the ground (range_noise)
    plane_distance_m: float = 0.0     # roofplanes.distance_m as used (resolve_plane_distance)

    @property
    def models(self) -> list[BuildingRecord]:
        return [r for r in self.records if r.solid is not None]


def _coverage(poly, xy: np.ndarray, cell: float = 1.0) -> float:
    xmin, ymin, xmax, ymax = poly.bounds
    grid = RasterGrid.covering(xmin, ymin, xmax, ymax, cell)
    cx, cy = grid.centres()
    inside = shapely.contains_xy(poly, cx.ravel(), cy.ravel())
    if not inside.any():
        return 0.0
    counts = R.cell_count(grid, xy).ravel()
    return float((counts[inside] > 0).mean())


def reconstruct(xyz: np.ndarray, ground: GroundResult, cfg: BuildingsConfig = BuildingsConfig(), *,
                rgb: np.ndarray | None = None, tree_mask: np.ndarray | None = None,
                mask_grid: RasterGrid | None = None, ortho: np.ndarray | None = None,
                ortho_grid: RasterGrid | None = None, classes: np.ndarray | None = None,
                number_of_returns: np.ndarray | None = None, footprints: Footprints | None = None,
                pool=None) -> BuildingsResult:
    """Building records from a metric cloud ``xyz`` ([N, 3], z up) and its ground result (the ground
    stage's, on the same points); ``ortho`` (an orthophoto in the same frame, with its grid) is what the
    ``lines`` method reads its roof lines from.

    Vegetation is removed by the cloud's ASPRS ``classes`` where ``cfg.classes`` uses them (then only
    class-6 points make buildings), else by :func:`~gsrecon.geom.vegetation.point_vegetation` (roughness,
    ``number_of_returns``), and by the tree mask and VDVI where given.

    With ``footprints`` (the user's, in the cloud's frame) each footprint is a building: its points above
    the ground (vegetation removed) are modelled within it, as given, and a footprint without enough points
    gets a record saying so; without them, buildings are DBSCAN clusters with regularised outlines.

    The buildings are modelled as ``cfg.parallel`` says (its ``auto`` worker count: :func:`modelling_workers`),
    in the worker processes ``pool`` (:func:`~gsrecon.core.parallel.worker_pool` of that config and
    :data:`WORKER_MODULES`, started by the caller ahead of its own work) or in ones started here, before
    the candidates are made."""
    cfg = dataclasses.replace(cfg, parallel=modelling_workers(cfg.parallel, len(xyz)))
    with contextlib.nullcontext(pool) if pool is not None else worker_pool(cfg.parallel, WORKER_MODULES) as pool:
        return _reconstruct(xyz, ground, cfg, rgb, tree_mask, mask_grid, ortho, ortho_grid, classes,
                            number_of_returns, footprints, pool)


def _reconstruct(xyz, ground, cfg, rgb, tree_mask, mask_grid, ortho, ortho_grid, classes, number_of_returns,
                 footprints, pool) -> BuildingsResult:
    xyz = check_cloud("input", xyz, 10, "building reconstruction")
    if len(ground.ground) != len(xyz):
        raise InputDataError(f"the ground result classifies {len(ground.ground)} points, the cloud has {len(xyz)}: "
                             f"it belongs to another cloud")
    if cfg.method == "lines" and (ortho is None or ortho_grid is None):
        raise InputDataError("method 'lines' reads roof lines from an orthophoto: none was given (--ortho)")
    ext = np.ptp(xyz, axis=0)
    if max(ext[0], ext[1]) < 5.0 or (np.abs(xyz[:, :2]).max() <= 180 and max(ext[0], ext[1]) < 1.0):
        raise InputDataError(f"the cloud spans {ext[0]:.4g} x {ext[1]:.4g} units: it looks like degrees or a "
                             f"non-metric frame; gsrecon needs a projected frame in metres")
    g = ground
    secs = {}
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
    use = class_use(classes, h, cfg.classes, cfg.candidates.min_height_m)
    # lidar or photogrammetry: whether the file records returns is the whole cloud's to say (a tree mask may
    # take every multiple return above the ground; a photogrammetric LAS may hold a field of ones)
    lidar = records_returns(number_of_returns)
    cfg = dataclasses.replace(cfg, vegetation=crown_max_share_for(cfg.vegetation, lidar))
    not_building = np.zeros(len(xyz), dtype=bool)
    readmitted = 0
    # the crowns are out ahead of the roof planes where a tree mask, the classes or the point rule on return
    # numbers took them (resolve_min_plane, resolve_plane_distance)
    crowns_out = tree_mask is not None or use.used
    if use.used:
        veg |= np.isin(classes, VEGETATION_CLASSES)
        not_building = ~np.isin(classes, BUILDING_CLASSES)
    elif rule_applies(cfg.vegetation):
        if lidar and veg.any():   # the mask's points on a roof: a laser reaches it beside and under a crown
            above = np.flatnonzero((h >= cfg.candidates.min_height_m) & ~(g.ground | noise))
            back = above[roof_under_mask(xyz[above], veg[above], cfg.vegetation)]
            veg[back] = False
            readmitted = len(back)
        tall = np.flatnonzero((h >= cfg.candidates.min_height_m) & ~(g.ground | noise | veg))
        returns = None if number_of_returns is None else np.asarray(number_of_returns)[tall]
        veg[tall[point_vegetation(xyz[tall], cfg.vegetation, number_of_returns=returns, recorded=lidar)]] = True
        crowns_out = crowns_out or uses_returns(cfg.vegetation, number_of_returns)   # the rule read them
    cfg = resolve_min_plane(cfg, crowns_out=crowns_out)
    # the clusters' own test (where the point rule runs): roof planes must hold enough of their points
    support_test = (not use.used and cfg.vegetation.min_plane_support > 0
                    and rule_applies(cfg.vegetation))
    h_masked = np.where(g.ground | noise | veg | not_building, -np.inf, h)
    cfg, noise_m = resolve_plane_distance(cfg, xyz[h_masked >= cfg.candidates.min_height_m], crowns_out=crowns_out)
    cands = C.cluster_candidates(xyz, h_masked, cfg.candidates) if footprints is None else []
    secs["candidates"] = time.perf_counter() - t

    t = time.perf_counter()
    records = []
    if footprints is None:
        for c in cands:
            if not c.ok:
                records.append(_no_model(c.id, c.status, len(c.index), c.footprint))
                continue
            try:
                fp = regularize(c.footprint, cfg.regularize_tolerance_m, cfg.regularize_angle_deg)
            except InputDataError as e:
                records.append(_no_model(c.id, f"no footprint ({e})", len(c.index), c.footprint))
                continue
            records.append(_job(c.id, fp, c.index, xyz, dtm, g.grid, cfg, ortho, ortho_grid, support_test))
    else:
        records = _footprint_jobs(footprints, xyz, h_masked, dtm, g.grid, cfg, ortho, ortho_grid)
    records = _run_jobs(records, cfg, pool)
    if footprints is not None:
        _footprint_attributes(records, footprints)
    secs["models"] = time.perf_counter() - t
    return BuildingsResult(records, float(g.ground.mean()),
                           {"ground": int(g.ground.sum()), "noise": int(noise.sum()), "vegetation": int(veg.sum()),
                            "not_building_class": int((not_building & ~(g.ground | noise | veg)).sum()),
                            "roof_under_mask": readmitted},
                           secs, use.to_json(), cfg.roofplanes.min_plane_m2, noise_m, cfg.roofplanes.distance_m)


def _no_model(bid: str, status: str, n: int, footprint) -> BuildingRecord:
    return BuildingRecord(bid, status, n, None, footprint, None, None, None, None, None)


@dataclasses.dataclass
class _Job:
    """One building to model, with all it needs: its points, base height and orthophoto crop, and whether
    its roof planes must hold enough of its points (:func:`~gsrecon.geom.vegetation.plane_support`)."""
    id: str
    footprint: object
    pts: np.ndarray
    z_base: float
    ortho: np.ndarray | None
    ortho_grid: RasterGrid | None
    support_test: bool = False


def _job(bid: str, fp, index: np.ndarray, xyz: np.ndarray, dtm: np.ndarray, grid: RasterGrid, cfg: BuildingsConfig,
         ortho, ortho_grid, support_test: bool = False) -> _Job:
    """The job of one building: its points ``xyz[index]`` over footprint ``fp``, its base (the lowest DTM
    height under the footprint's outline and points), and the orthophoto around it (the ``lines`` method's,
    with more margin than it crops itself, so that it sees the same pixels)."""
    ring = np.asarray(fp.exterior.coords)
    z_base = float(min(R.sample_bilinear(dtm, grid, ring).min(), R.sample_bilinear(dtm, grid, xyz[index, :2]).min()))
    if ortho is not None and ortho_grid is not None:
        cropped = C.ortho_crop(ortho, ortho_grid, fp, cfg.stepped.crop_margin_m + 2 * ortho_grid.gsd_m)
        if cropped is not None:
            ortho, ortho_grid = cropped
    return _Job(bid, fp, xyz[index], z_base, ortho, ortho_grid, support_test)


AUTO_POINTS_PER_WORKER = 100_000   # parallel.workers auto: a worker process per this many points of the cloud


def modelling_workers(parallel: ParallelConfig, n_points: int) -> ParallelConfig:
    """``parallel`` with its worker count for a cloud of ``n_points``: ``auto`` is one worker per
    :data:`AUTO_POINTS_PER_WORKER` points, at most one per thread (``GSRECON_NUM_THREADS``). A worker
    costs about 1 s of start-up (spawn and imports, :func:`~gsrecon.core.parallel.worker_pool`), hidden
    behind the ground filter and the candidates where the cloud is large enough for them to take that long,
    and worth it only where there are buildings enough to share: a small cloud's buildings are modelled in
    this process."""
    if parallel.workers != "auto":
        return parallel
    return dataclasses.replace(parallel, workers=max(1, min(num_threads(), n_points // AUTO_POINTS_PER_WORKER)))


WORKER_MODULES = ("gsrecon.geom.buildings", "trimesh", "manifold3d")   # what a worker modelling buildings
# imports as it starts (the solid checks import trimesh, 0.2 s, on first use)


def _run_jobs(items: list, cfg: BuildingsConfig, pool=None) -> list[BuildingRecord]:
    """Records in the order of ``items``: jobs modelled (:func:`~gsrecon.core.parallel.map_ordered` with
    ``cfg.parallel`` and ``pool``, the buildings of most points first), records passed through."""
    jobs = [x for x in items if isinstance(x, _Job)]
    done = iter(map_ordered(functools.partial(_model, cfg=cfg), jobs, cfg.parallel,
                            cost=lambda j: len(j.pts), pool=pool))
    return [next(done) if isinstance(x, _Job) else x for x in items]


def _model(job: _Job, cfg: BuildingsConfig) -> BuildingRecord:
    """The record of one building: its model over its footprint from its points, by ``cfg.method``; the
    LoD1.2 box where the method gives no solid."""
    bid, fp, pts, z_base = job.id, job.footprint, job.pts, job.z_base
    n = len(pts)
    zr = pts[:, 2]
    z_roof = float(np.median(zr))
    thinned = thin_xy(pts, cfg.thin_cell_m)
    planes = None
    if job.support_test:
        spacing = point_spacing(thinned)
        # the support is tested on each point's own normal: the flattest of its neighbours' neighbourhoods
        # (roofplanes.normal_choices) makes a crown's points look flat too
        own = cfg.roofplanes.normal_choices <= 1
        planes = grow_roof_planes(thinned, cfg.roofplanes if own else
                                  dataclasses.replace(cfg.roofplanes, normal_choices=1), spacing_m=spacing)
        share = plane_support(len(thinned), planes)
        face = max((face_area(p.index, p.normal, spacing) for p in planes), default=0.0)
        if share < cfg.vegetation.min_plane_support and face < cfg.lod22.min_plane_area_m2:
            return _no_model(bid, f"vegetation-like (its roof planes hold {share:.0%} of its points, less than "
                                  f"{cfg.vegetation.min_plane_support:.0%}, and the largest is {face:.1f} m², no "
                                  f"roof face of {cfg.lod22.min_plane_area_m2:g} m²)", n, fp)
        if not own:
            planes = None           # the model grows its planes on the chosen normals
    m = METHODS[cfg.method](bid, fp, z_base, thinned, cfg, job.ortho, job.ortho_grid, planes=planes,
                            crowns=job.support_test)
    solid, note, rmse = m.solid, m.note, m.rmse_m
    if m.vegetation:
        return _no_model(bid, note, n, fp)
    if m.footprint is not None:          # the model stands on less than the cluster's outline
        fp = m.footprint
    if solid is None:
        try:
            solid = prism(bid, fp, z_base, z_roof)
        except InputDataError as e:
            return _no_model(bid, str(e), n, fp)
        rmse = float(np.sqrt(np.mean((zr - z_roof) ** 2)))
    else:
        z_roof = float(solid.vertices[:, 2].max())
    problems = [] if m.checked and solid is m.solid else check_solid(solid)
    cov = _coverage(fp, pts[:, :2])
    n_roof = solid.semantics.count("RoofSurface")
    status = model_status(solid.lod, LOD_OF[cfg.method], rmse, cfg.max_rmse_m, problems, note)
    solid.attributes.update({"measuredHeight": round(z_roof - z_base, 3),
                             "roofType": {"1.2": "flat (LoD1.2)", "1.3": f"stepped ({n_roof} blocks)"}.get(
                                 solid.lod, f"planes ({n_roof})"),
                             "roofPlanes": n_roof, "rmse_m": round(rmse, 3), "status": status, "lod": solid.lod,
                             "coverage": round(cov, 3), "method": cfg.method, "note": note})
    return BuildingRecord(bid, status, n, solid, fp, z_roof - z_base, z_base, z_roof, rmse, cov, problems)


def _footprint_jobs(footprints: Footprints, xyz: np.ndarray, h_masked: np.ndarray, dtm: np.ndarray,
                    grid: RasterGrid, cfg: BuildingsConfig, ortho, ortho_grid) -> list:
    """One job (or record, without enough points) per user footprint: the building points inside it
    (STRtree query), modelled within it; then one record per footprint left out."""
    tall = np.flatnonzero(h_masked >= cfg.candidates.min_height_m)
    tree = shapely.STRtree(footprints.polygons)
    pt, poly = tree.query(shapely.points(xyz[tall, :2]), predicate="within")
    order = np.argsort(poly, kind="stable")
    pt, poly = pt[order], poly[order]
    starts = np.searchsorted(poly, np.arange(len(footprints) + 1))
    items = []
    for k, (fid, fp) in enumerate(zip(footprints.ids, footprints.polygons)):
        index = np.sort(tall[pt[starts[k]:starts[k + 1]]])
        if len(index) < cfg.candidates.min_points:
            items.append(_no_model(fid, f"too few points ({len(index)} < {cfg.candidates.min_points} above "
                                        f"{cfg.candidates.min_height_m} m inside the footprint)", len(index), fp))
        else:
            items.append(_job(fid, fp, index, xyz, dtm, grid, cfg, ortho, ortho_grid))
    for fid, why in footprints.left_out.items():
        items.append(_no_model(fid, f"footprint left out ({why})", 0, None))
    return items


def _footprint_attributes(records: list[BuildingRecord], footprints: Footprints) -> None:
    """Each record of a user footprint names it (and its repair)."""
    for rec in records:
        fid = rec.id
        rec.footprint_id, rec.footprint_repair = fid, footprints.repaired.get(fid)
        if rec.solid is not None:
            rec.solid.attributes["footprint_id"] = fid
            if fid in footprints.repaired:
                rec.solid.attributes["footprint_repair"] = footprints.repaired[fid]


def model_status(lod: str, asked_lod: str, rmse: float, max_rmse: float, problems: list, note: str) -> str:
    """A model's status: ``ok`` only for a valid solid at the LoD asked for whose roof points lie within
    ``max_rmse`` (RMSE) of it; a lower LoD (``fallback``) or a larger RMSE (``poor fit``) says so."""
    if problems:
        return "invalid solid"
    if lod < asked_lod:
        return f"fallback to LoD{lod} ({note})" if note else f"fallback to LoD{lod}"
    if rmse > max_rmse:
        return f"poor fit (roof RMSE {rmse:.2f} m > {max_rmse} m)"
    return "ok"


def resolve_min_plane(cfg: BuildingsConfig, crowns_out: bool) -> BuildingsConfig:
    """``cfg`` with ``roofplanes.min_plane_m2`` chosen where it is None (auto): :data:`MASKED_MIN_PLANE_M2`
    when the crowns are taken out ahead of the roof planes (``crowns_out``: a tree mask, the cloud's classes,
    or the point rule on lidar return numbers, :func:`~gsrecon.geom.vegetation.uses_returns`), else 0 (the
    fewest points of a plane fixed: crowns left in would make small planes too)."""
    if cfg.roofplanes.min_plane_m2 is not None:
        return cfg
    area = MASKED_MIN_PLANE_M2 if crowns_out else 0.0
    return dataclasses.replace(cfg, roofplanes=dataclasses.replace(cfg.roofplanes, min_plane_m2=area))


def resolve_plane_distance(cfg: BuildingsConfig, pts: np.ndarray, crowns_out: bool) -> tuple[BuildingsConfig, float]:
    """The noise of ``pts`` (the points the buildings are made of, thinned as they are modelled;
    :func:`~gsrecon.geom.roofplanes.range_noise`), or ``roofplanes.noise_m`` where given, and ``cfg`` with
    ``roofplanes.distance_m`` the tolerance for it (:func:`~gsrecon.geom.roofplanes.plane_distance`) where
    the crowns are taken out ahead of the roof planes (``crowns_out``: a tree mask, the cloud's classes, or
    the point rule on lidar return numbers). One tolerance for the whole cloud: the noise is the sensor's
    (or the matcher's), not a building's. Where the point rule has roughness alone to go by (an image-based
    cloud without a mask), ``distance_m`` stays (the noise is still read, for the report): a wider tolerance
    lets a crown's points make planes that hold them, and pass the plane-support and crown-plane tests
    (`docs/buildings.md`)."""
    rp = cfg.roofplanes
    noise = rp.noise_m if rp.noise_m is not None else range_noise(thin_xy(pts, cfg.thin_cell_m)) if len(pts) else 0.0
    if not (crowns_out and rp.noise_factor):
        return cfg, noise
    return dataclasses.replace(cfg, roofplanes=dataclasses.replace(rp, distance_m=plane_distance(rp, noise))), noise


def thin_xy(pts: np.ndarray, cell_m: float) -> np.ndarray:
    """One point (the first) per ``cell_m`` square in xy: a dense image-based cloud (hundreds of points
    per m²) thinned to lidar density before the roof modelling, whose neighbour searches grow with it.
    ``cell_m`` 0 keeps every point."""
    if not cell_m:
        return pts
    first = one_per_cell(cell_keys(pts[:, :2], cell_m))
    return pts if len(first) > 0.8 * len(pts) else pts[first]
