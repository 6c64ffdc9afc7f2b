"""The building stage: a cloud (plus an optional tree mask) to one record per building candidate.

Today's method is ``boxes`` (LoD1.2): ground filter, noise, tree mask / VDVI, height above the DTM,
DBSCAN candidates, regularised footprints, one prism per building from the lowest DTM height under its
footprint to the median height of its points. Sloped-roof LoD2.2 (``planes``/``lod22``) is issue #5's
remaining work; asking for it is an error, not a silent fallback.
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
from gsrecon.geom.ground import GroundConfig, ground_filter

METHODS = ("boxes",)


@dataclasses.dataclass(frozen=True)
class BuildingsConfig:
    method: str = "boxes"
    ground: GroundConfig = dataclasses.field(default_factory=GroundConfig)
    noise: C.NoiseConfig = dataclasses.field(default_factory=C.NoiseConfig)
    candidates: C.CandidateConfig = dataclasses.field(default_factory=C.CandidateConfig)
    vdvi_threshold: float = 0.05       # points with a green/blue/red VDVI above it are dropped (colour clouds)
    use_vdvi: bool = False             # off by default: green roofs are green too; the tree mask is the tool
    regularize_tolerance_m: float = 0.5
    regularize_angle_deg: float = 15.0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"buildings.method {self.method!r} is not built yet; available: {', '.join(METHODS)}")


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
                tree_mask: np.ndarray | None = None, mask_grid: RasterGrid | None = None) -> BuildingsResult:
    """Building records from a metric cloud ``xyz`` ([N, 3], z up)."""
    xyz = check_cloud("input", xyz, 10, "building reconstruction")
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
    h = C.height_above(xyz, g.dtm, g.grid)
    h_masked = np.where(g.ground | noise | veg, -np.inf, h)
    cands = C.cluster_candidates(xyz, h_masked, cfg.candidates)
    secs["candidates"] = time.perf_counter() - t

    t = time.perf_counter()
    dtm = R.fill_smooth(g.dtm) if not np.isfinite(g.dtm).all() else g.dtm
    records = []
    for c in cands:
        n = len(c.index)
        if not c.ok:
            records.append(BuildingRecord(c.id, c.status, n, None, c.footprint, None, None, None, None, None))
            continue
        try:
            fp = regularize(c.footprint, cfg.regularize_tolerance_m, cfg.regularize_angle_deg)
        except InputDataError as e:
            records.append(BuildingRecord(c.id, f"no footprint ({e})", n, None, c.footprint, None, None, None,
                                          None, None))
            continue
        ring = np.asarray(fp.exterior.coords)
        inner = xyz[c.index, :2]
        z_base = float(min(R.sample_bilinear(dtm, g.grid, ring).min(), R.sample_bilinear(dtm, g.grid, inner).min()))
        zr = xyz[c.index, 2]
        z_roof = float(np.median(zr))
        try:
            solid = prism(c.id, fp, z_base, z_roof)
        except InputDataError as e:
            records.append(BuildingRecord(c.id, str(e), n, None, fp, None, None, None, None, None))
            continue
        problems = check_solid(solid)
        rmse = float(np.sqrt(np.mean((zr - z_roof) ** 2)))
        cov = _coverage(fp, inner)
        solid.attributes.update({"measuredHeight": round(z_roof - z_base, 3), "roofType": "flat (LoD1.2)",
                                 "roofPlanes": 1, "rmse_m": round(rmse, 3), "status": "ok",
                                 "coverage": round(cov, 3), "method": cfg.method})
        records.append(BuildingRecord(c.id, "ok" if not problems else "invalid solid", n, solid, fp,
                                      z_roof - z_base, z_base, z_roof, rmse, cov, problems))
    secs["models"] = time.perf_counter() - t
    return BuildingsResult(records, float(g.ground.mean()),
                           {"ground": int(g.ground.sum()), "noise": int(noise.sum()), "vegetation": int(veg.sum())},
                           secs)


def planes_json(result: BuildingsResult) -> dict:
    """The roof planes of the models in the ground truth's ``planes.json`` format."""
    planes = []
    for r in result.models:
        ring = np.asarray(r.footprint.exterior.coords)[:-1]
        planes.append({"building_id": r.id, "normal": [0.0, 0.0, 1.0], "d": -r.z_roof,
                       "polygon": [[float(x), float(y), r.z_roof] for x, y in ring],
                       "area_m2": round(float(r.footprint.area), 4), "n_points": r.n_points})
    return {"planes": planes}


def write_buildings(out_dir, result: BuildingsResult, *, source: str = "", config: BuildingsConfig | None = None) -> dict:
    """``buildings.city.json``, ``buildings.obj``, ``buildings.stl``, ``footprints.geojson``,
    ``planes.json`` and ``report.json`` in ``out_dir`` (each written whole or not at all)."""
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
    report = {"source": source, "buildings": len(result.records), "models": len(models),
              "valid": sum(1 for r in models if not r.problems), "ground_share": result.ground_share,
              "removed": result.removed, "seconds": result.seconds, "records": [r.to_json() for r in result.records],
              "config": to_dict(config) if config else None}
    write_json(out / "report.json", report)
    return report
