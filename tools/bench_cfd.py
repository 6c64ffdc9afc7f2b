"""The cfd stage's figures (docs/cfd.md): the empty-domain homogeneity test and one town's cases.

    python tools/bench_cfd.py --work /tmp/bench_cfd [--town runs/demo/buildings --dtm runs/demo/ground/dtm.tif
        --trees runs/demo/synth/gt/trees.json] [--cells coarse,base,fine] [--cell-m 6 --building-cell-m 1.5]
        [--iterations 1000] [--processes 2] [--comfort-directions 0,40,...] [--json docs/bench/cfd.json]

Homogeneity: the ABL over flat ground, 300 m x 60 m x 60 m, meshed as for 10 m buildings; the speed at 2, 5,
10 and 20 m half a cell from the inlet and from the outlet. Town (a CityJSON file or a buildings folder, default
the tiny synthetic town made in WORK): one case per mesh of ``--cells`` for the west wind (``WORK/town_CELLS``),
each step's time; with all three, their GCI (``WORK/gci.json``, as ``gsrecon cfd-gci``) and the base case's
speed-ratio raster (``WORK/ratio_base.tif``, ``.png``). ``--comfort-directions``: the cfd stage for those
directions on the base mesh of the default cells (``--comfort-cell-m``) and the comfort under the shipped
synthetic station year, each direction's sector 360 / n wide (``WORK/comfort/``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", required=True)
    p.add_argument("--town", help="buildings (CityJSON or folder); default: the tiny synthetic town's truth")
    p.add_argument("--cells", default="coarse")
    p.add_argument("--iterations", type=int, default=300)
    p.add_argument("--cell-m", type=float, default=0.0, help="the base mesh's background cell (0: H / 3)")
    p.add_argument("--building-cell-m", type=float, default=0.0, help="the base mesh's cell at the buildings (0: H / 6)")
    p.add_argument("--dtm", help="the terrain (GeoTIFF)")
    p.add_argument("--trees", help="tree crowns (trees.json)")
    p.add_argument("--processes", type=int, default=1, help="MPI ranks")
    p.add_argument("--comfort-directions", help="e.g. 0,40,80,120,160,200,240,280,320")
    p.add_argument("--comfort-cell-m", type=float, default=8.0)
    p.add_argument("--json")
    p.add_argument("--resume", action="store_true", help="keep the cases WORK holds solved with the same config")
    args = p.parse_args(argv)
    os.environ.setdefault("GSRECON_QUIET", "1")
    from gsrecon.cfd.case import CfdConfig, write_case, write_empty_case
    from gsrecon.cfd.geometry import load_geometry
    from gsrecon.cfd.comfort import ComfortConfig, comfort
    from gsrecon.cfd.gci import case_gci
    from gsrecon.cfd.grid import ratio_rasters
    from gsrecon.cfd.run import run_case
    from gsrecon.pipeline.run import SYNTH_STATION
    from gsrecon.pipeline.runs.cfd import run_cfd
    from gsrecon.core.io.atomic import write_json
    from gsrecon.core.runtime import configure_threads

    configure_threads()
    work = pathlib.Path(args.work)
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count()}
    def solved(case: pathlib.Path, cfg) -> bool:     # --resume: a case solved before with this config is kept
        return args.resume and (case / "results.json").is_file() and \
            json.loads((case / "case.json").read_text())["config"] == json.loads(json.dumps(dataclasses.asdict(cfg)))

    empty_cfg = CfdConfig(iterations=args.iterations)
    if solved(work / "empty", empty_cfg):
        info = json.loads((work / "empty" / "case.json").read_text())
    else:
        info = write_empty_case(work / "empty", empty_cfg, length_m=300, width_m=60, height_m=60, scale_m=10)
    res = run_case(work / "empty", restart=not solved(work / "empty", empty_cfg))
    zs = info["heights_m"]
    out["homogeneity"] = {"cells": res.cells, "iterations": res.iterations, "converged": res.converged,
                          "seconds": res.timings,
                          "rows": [{"z_m": z, "inlet_ms": round(float(res.speeds[i]), 4),
                                    "outlet_ms": round(float(res.speeds[len(zs) + i]), 4),
                                    "change": round(float(res.speeds[len(zs) + i] / res.speeds[i] - 1), 4)}
                                   for i, z in enumerate(zs)]}
    town = pathlib.Path(args.town) if args.town else None
    if town is None:
        from gsrecon.synth import preset, synthesize

        town = work / "town_tiny_0"
        if not (town / "gt/buildings.city.json").exists():
            synthesize(preset("tiny", seed=0), town)
        town = town / "gt"
    geom = load_geometry(town, dtm=args.dtm, trees=args.trees)
    cases = {}
    for cells in args.cells.split(","):
        cfg = CfdConfig(cells=cells, iterations=args.iterations, cell_m=args.cell_m,
                        building_cell_m=args.building_cell_m, processes=args.processes)
        case = work / f"town_{cells}"
        t = time.perf_counter()
        keep = solved(case, cfg)
        if not keep:
            write_case(case, geom, 270.0, cfg)
        r = run_case(case, restart=not keep, np_=args.processes)
        cases[cells] = {**r.summary(), "timings": r.timings, "resumed": keep,
                        "wall_s": round(sum(r.timings.values()) if keep else time.perf_counter() - t, 1),
                        "speeds": r.speeds.tolist()}
    out["town"] = {"buildings": str(town), "tallest_m": geom.tallest_m,
                   "cases": {k: {kk: vv for kk, vv in v.items() if kk != "speeds"} for k, v in cases.items()}}
    if {"coarse", "base", "fine"} <= set(cases):
        doc = case_gci(work / "town_coarse", work / "town_base", work / "town_fine")
        write_json(work / "gci.json", doc)
        out["town"]["gci"] = {"r": doc["r"], "cells": doc["cells"], **doc["variables"]["speed"]["summary"]}
        world = json.loads((work / "town_base" / "case.json").read_text())["probes_world"]
        r4 = lambda v: None if v is None else round(v, 4)                        # noqa: E731
        out["town"]["gci_points"] = {               # per monitoring point, compact (WORK/gci.json has all)
            "columns": ["x", "y", "f_coarse", "f_base", "f_fine", "convergence", "p", "gci_fine_pct"],
            "rows": [[round(w[0], 2), round(w[1], 2), r4(g["f_coarse"]), r4(g["f_base"]), r4(g["f_fine"]),
                      g["convergence"], r4(g["p"]), r4(g["gci_fine_pct"])]
                     for w, g in zip(world, doc["variables"]["speed"]["points"])]}
        rows = ratio_rasters(work, [{"case": "town_base", "direction_deg": 270.0}], town, work)
        out["town"]["raster"] = {k: rows[0][k] for k in ("raster", "points", "source", "model")}
        out["town"]["raster"]["loo_rmse"] = {m: v["rmse"] for m, v in rows[0]["loo"].items()}
    if args.comfort_directions:
        dirs = tuple(float(d) for d in args.comfort_directions.split(","))
        cfg = CfdConfig(directions_deg=dirs, cells="base", iterations=args.iterations, cell_m=args.comfort_cell_m,
                        processes=args.processes)
        t = time.perf_counter()
        rep = run_cfd({"buildings": town, "dtm": args.dtm, "trees": args.trees}, work / "comfort9", cfg)
        info = comfort(work / "comfort9", SYNTH_STATION, work / "comfort",
                       ComfortConfig(sector_deg=360.0 / len(dirs)))
        out["comfort"] = {"directions": list(dirs), "cases": rep.table[1], "wall_s": round(time.perf_counter() - t, 1),
                          "points": info["points"], "share_of_records_simulated": info["share_of_records_simulated"],
                          "categories": info["categories"], "climate": info["climate"]}
    if args.json:
        write_json(args.json, out)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
