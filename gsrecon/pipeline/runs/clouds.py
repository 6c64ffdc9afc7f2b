"""The runs of the cloud stages: ``canopy``, ``ground`` and ``buildings``."""

from __future__ import annotations

import logging
import pathlib
import time

import numpy as np

from gsrecon.core.crs import common_crs, crs_label
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.clouds import PointCloud
from gsrecon.core.io.rasters import geotiff_info, write_geotiff
from gsrecon.core.parallel import worker_pool
from gsrecon.geom.buildings import WORKER_MODULES, BuildingsConfig, modelling_workers, reconstruct
from gsrecon.geom.buildings_io import write_buildings
from gsrecon.geom.canopy import CanopyConfig, canopy_labels
from gsrecon.geom.classes import ground_class_use
from gsrecon.geom.ground import (GroundConfig, GroundResult, ground_filter, ground_from_classes, read_ground,
                                 write_ground)
from gsrecon.pipeline.runs.inputs import cloud_input, footprints_input, raster_input, target_crs, without
from gsrecon.pipeline.stage import StageReport

log = logging.getLogger(__name__)


def run_canopy(inputs: dict, out: pathlib.Path, cfg: CanopyConfig) -> StageReport:
    """Tree-canopy labels of ``inputs['cloud']`` on the grid and CRS of the orthophoto ``inputs['ortho']``:
    ``canopy.tif`` (1 canopy, 0 not, 255 unlabelled) and ``report.json``; a training label for the tree U-Net."""
    info = geotiff_info(inputs["ortho"])
    if info.crs is None:
        raise InputDataError(f"{inputs['ortho']}: the orthophoto names no CRS; the cloud cannot be placed on it")
    t0 = time.perf_counter()
    c = canopy_labels(inputs["cloud"], info.grid, info.crs, cfg)
    label = np.where(c.valid, c.mask.astype(np.uint8), 255).astype(np.uint8)
    write_geotiff(out / "canopy.tif", label, info.grid, crs=info.crs, nodata=255)
    dt = time.perf_counter() - t0
    summary = {**c.info, "grid": info.grid.to_json(), "crs": crs_label(info.crs)}
    write_json(out / "report.json", summary)
    return StageReport(summary, {"canopy": round(dt, 3)})


def run_ground(inputs: dict, out: pathlib.Path, cfg: GroundConfig) -> StageReport:
    """``ground.las``, ``dtm.tif``, ``dsm.tif`` and the report of ``inputs['cloud']`` (a path or a :class:`PointCloud`);
    the :class:`GroundResult` travels on in memory to the buildings of the same run."""
    cloud, source = cloud_input(inputs, "ground filtering")
    try:
        use = ground_class_use(cloud.fields.get("classification"), cfg.classes)
        res = ground_from_classes(cloud.xyz, cloud.fields["classification"], cfg) if use.used else \
            ground_filter(cloud.xyz, cfg, rgb=cloud.fields.get("rgb"),
                          returns=(cloud.fields.get("return_number"), cloud.fields.get("number_of_returns")))
    except InputDataError as e:
        raise InputDataError(f"{source}: {e}") from None
    rep = write_ground(out, cloud, res, source=source, config=cfg)
    summary = {**without(rep, "config", "outputs"), "classes_used": use.used, "classes": use.reason}
    return StageReport(summary, {k: round(v, 3) for k, v in res.seconds.items()}, result=res)


def ground_of(value, cloud: PointCloud, source: str, out: pathlib.Path, cfg: GroundConfig | None = None
              ) -> GroundResult:
    """The ground result the buildings stage stands on: one from this run (in memory), a ground folder, or
    (None) the ground stage (with ``cfg``) run now on the same cloud into ``out/ground``, saying so."""
    if isinstance(value, GroundResult):
        return value
    if value is not None:
        return read_ground(value, len(cloud))
    log.warning("no ground result given: running the ground stage first, into %s", out / "ground")
    return run_ground({"cloud": cloud, "source": source}, out / "ground", cfg or GroundConfig()).result


def run_buildings(inputs: dict, out: pathlib.Path, cfg: BuildingsConfig, *, ground_cfg: GroundConfig | None = None
                  ) -> StageReport:
    """Solids of ``inputs['cloud']`` on its ground result (``ground``: a ground folder or this run's result;
    without one the ground stage runs first, with ``ground_cfg``), with the optional tree mask (``tree_mask``,
    ``tree_mask_grid`` for a PNG's JSON grid) and orthophoto (``ortho``, ``ortho_grid``)."""
    cloud, source = cloud_input(inputs, "building reconstruction")
    parallel = modelling_workers(cfg.parallel, len(cloud))
    # the workers start first, beside the reading and the ground filter
    with worker_pool(parallel, WORKER_MODULES) as pool:
        mask = grid = ortho = ortho_grid = None
        crss = {source: cloud.crs}
        target = target_crs(inputs)
        if inputs.get("tree_mask"):
            mask_r = raster_input(inputs["tree_mask"], inputs.get("tree_mask_grid"), target)
            mask, grid, crss[str(inputs["tree_mask"])] = mask_r.array, mask_r.grid, mask_r.crs
        if inputs.get("ortho"):
            ortho_r = raster_input(inputs["ortho"], inputs.get("ortho_grid"), target)
            ortho, ortho_grid, crss[str(inputs["ortho"])] = ortho_r.array, ortho_r.grid, ortho_r.crs
            if ortho.ndim not in (2, 3):
                raise InputDataError(f"{inputs['ortho']}: an orthophoto must be a grey or colour image, "
                                     f"got shape {ortho.shape}")
        footprints = None
        if inputs.get("footprints"):
            footprints = footprints_input(inputs["footprints"], inputs.get("footprint_id") or "id", target)
            crss[str(inputs["footprints"])] = footprints.crs
        crs = common_crs(crss)
        ground = ground_of(inputs.get("ground"), cloud, source, out, ground_cfg)
        try:
            res = reconstruct(cloud.xyz, ground, cfg, rgb=cloud.fields.get("rgb"), tree_mask=mask, mask_grid=grid,
                              ortho=ortho, ortho_grid=ortho_grid, classes=cloud.fields.get("classification"),
                              number_of_returns=cloud.fields.get("number_of_returns"), footprints=footprints, pool=pool)
        except InputDataError as e:
            raise InputDataError(f"{source}: {e}") from None
    rep = write_buildings(out, res, source=source, config=cfg, ortho=ortho, ortho_grid=ortho_grid, crs=crs)
    rows = [r.to_json() for r in res.records]
    summary = {"method": cfg.method, "models": rep["models"], "valid": rep["valid"], "candidates": rep["buildings"],
               "lod22": sum(1 for r in res.models if r.solid.lod == "2.2"),
               "ok": sum(r.status == "ok" for r in res.models),
               "fallback": sum(r.status.startswith("fallback") for r in res.models),
               "poor_fit": sum(r.status.startswith("poor fit") for r in res.models),
               "classes_used": res.classes.get("used"), "classes": res.classes.get("reason")}
    return StageReport(summary, {k: round(v, 3) for k, v in res.seconds.items()},
                       table=(["id", "status", "n_points", "height_m", "rmse_m", "coverage", "footprint_area_m2",
                               "valid"], rows), failed="" if rep["valid"] == rep["models"] else "invalid solids")

