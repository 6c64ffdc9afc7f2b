"""The run of the urban wind (``cfd``)."""

from __future__ import annotations

import json
import logging
import pathlib
import shutil
import time

from gsrecon.cfd.case import CfdConfig, write_case
from gsrecon.cfd.comfort import ComfortConfig, comfort
from gsrecon.cfd.geometry import crowns_from_mask, load_geometry, write_trees
from gsrecon.cfd.grid import ratio_rasters
from gsrecon.cfd.run import run_case
from gsrecon.core.config import to_dict
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.rasters import read_raster
from gsrecon.pipeline.stage import StageReport

log = logging.getLogger(__name__)


def run_cfd(inputs: dict, out: pathlib.Path, cfg: CfdConfig, *, restart: bool = False) -> StageReport:
    """The wind around the buildings ``inputs['buildings']`` (a CityJSON file or the buildings stage's folder;
    ``dtm``: the ground's DTM, whose median under the buildings is the ground height and whose relief is
    the case's terrain): per direction of
    ``cfg.directions_deg`` the OpenFOAM case ``wind_DDD/`` written, meshed, checked and solved, with
    ``results.csv`` (speed and speed ratio at the monitoring points), ``sample.csv`` (the pedestrian-level
    cells) and the kriged raster of the ratio,
    ``ratio_DDD.tif`` (2 m; ``gsrecon cfd-grid`` for other settings); ``cfd.json`` lists them. With
    ``wind`` (a station's records) also the pedestrian comfort at the points, in ``comfort/`` (its map over
    the orthophoto ``ortho`` where one is given). A case already
    written with the same config is resumed from its latest written time. Trees: the crowns of ``trees``
    (a trees.json), else of the tree mask ``tree_mask`` with the heights of ``dsm`` over ``dtm``
    (``trees.json`` written here)."""
    trees = inputs.get("trees")
    if not trees and inputs.get("tree_mask"):
        if not (inputs.get("dsm") and inputs.get("dtm")):
            raise InputDataError(f"{inputs['tree_mask']}: tree crowns from a mask need a DSM and a DTM "
                                 f"(--dsm, --dtm) for their heights")
        crowns = crowns_from_mask(read_raster(inputs["tree_mask"]), read_raster(inputs["dsm"]),
                                  read_raster(inputs["dtm"]))
        trees = out / "trees.json"
        write_trees(trees, crowns, source=str(inputs["tree_mask"]))
        log.info("cfd: %d tree crowns from %s", len(crowns), inputs["tree_mask"])
    geom = load_geometry(inputs["buildings"], dtm=inputs.get("dtm"), trees=trees)
    rows, timings = [], {}
    for d in cfg.directions_deg:
        case = out / f"wind_{round(d) % 360:03d}"
        info = case / "case.json"
        same = info.is_file() and json.loads(info.read_text()).get("config") == json.loads(json.dumps(to_dict(cfg)))
        if restart or not same:
            shutil.rmtree(case, ignore_errors=True)
            write_case(case, geom, d, cfg)
        res = run_case(case, np_=cfg.processes)
        rows.append({"direction_deg": d, "case": case.name, **res.summary()})
        timings.update({f"{case.name} {k}": v for k, v in res.timings.items()})
    t0 = time.perf_counter()
    try:
        rasters = ratio_rasters(out, rows, inputs["buildings"], out)
    except InputDataError as e:        # too few points to krige: the cases stand, without a raster
        log.warning("cfd: no speed-ratio raster: %s", e)
        rasters = []
    timings["ratio rasters"] = round(time.perf_counter() - t0, 3)
    summary = {"directions": len(rows), "buildings": len(geom.ids), "tallest_m": round(geom.tallest_m, 2),
               "rasters": len(rasters),
               "cells": max(r["cells"] for r in rows), "converged": sum(bool(r["converged"]) for r in rows),
               "residual_drop_min_orders": min((r["residual_drop_min_orders"] for r in rows
                                                if r["residual_drop_min_orders"] is not None), default=None),
               "ratio_max": max(r["ratio_max"] or 0 for r in rows)}
    index = {"summary": summary, "cases": rows, "buildings": str(inputs["buildings"]), "config": to_dict(cfg),
             "rasters": rasters}
    write_json(out / "cfd.json", index)
    if inputs.get("wind"):             # a station's records: the comfort at the points
        info = comfort(out, inputs["wind"], out / "comfort", ComfortConfig(), ortho=inputs.get("ortho"))
        summary.update(comfort_points=info["points"], comfort_share_of_records=info["share_of_records_simulated"])
        write_json(out / "cfd.json", {**index, "comfort": {"station": str(inputs["wind"]),
                                                           "categories": info["categories"]}})
    return StageReport(summary, timings, table=(["direction_deg", "case", "cells", "iterations", "converged",
                                                 "residual_drop_min_orders", "ratio_median", "ratio_max",
                                                 "seconds"], rows))

