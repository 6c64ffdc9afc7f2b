"""Urban wind: ``cfd`` (OpenFOAM cases per wind direction, meshed and solved) and ``cfd-gci`` (the grid
convergence index over three meshes of one direction)."""

from __future__ import annotations

import dataclasses
import pathlib

from gsrecon.cfd.comfort import ComfortConfig, comfort
from gsrecon.cfd.gci import case_gci
from gsrecon.cfd.grid import GridConfig, ratio_rasters
from gsrecon.cfd.run import read_cfd_run
from gsrecon.cli.common import command, command_config, print_config, run_stage, stage_config, table
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.pipeline.run import SYNTH_STATION


def cmd_cfd(args) -> int:
    values = {}
    if args.directions:
        values["directions_deg"] = [float(d) for d in args.directions.split(",")]
    for key in ("cells", "iterations", "processes"):
        if getattr(args, key) is not None:
            values[key] = getattr(args, key)
    cfg = stage_config(args, "cfd", values=values or None)
    run_stage("cfd", {"buildings": args.buildings, "dtm": args.dtm, "trees": args.trees,
                      "tree_mask": args.tree_mask, "dsm": args.dsm}, args.out, cfg,
              restart=args.restart)
    return 0


def cmd_gci(args) -> int:
    doc = case_gci(args.coarse, args.base, args.fine)
    rows = [{"variable": k, **v["summary"]} for k, v in doc["variables"].items()]
    print(table(rows, ["variable", "n", "monotone", "divergent", "oscillatory", "converged", "gci_fine_max_pct",
                       "gci_fine_median_pct", "p_median"]))
    write_json(args.out, doc)
    print(f"GCI over {rows[0]['n']} points, r = {doc['r']:.3f} -> {args.out}")
    return 0


def cmd_comfort(args) -> int:
    cfg = command_config(ComfortConfig, args, "comfort")
    if args.records:
        cfg = dataclasses.replace(cfg, records=args.records)
    if args.criteria:
        cfg = dataclasses.replace(cfg, criteria=args.criteria)
    print_config("comfort", cfg)
    info = comfort(args.cfd, args.wind or SYNTH_STATION, args.out, cfg, ortho=args.ortho)
    print(table(info["climate"], ["direction_deg", "mean_speed_ms", "A", "c", "k", "mu"]))
    cats = ", ".join(f"{k}: {v}" for k, v in info["categories"].items())
    print(f"comfort at {info['points']} points ({cfg.criteria}; {info['share_of_records_simulated']:.0%} of the "
          f"{info['records']} records in simulated sectors): {cats} -> {args.out}")
    return 0


def cmd_grid(args) -> int:
    cfg = command_config(GridConfig, args, "grid")
    if args.gsd:
        cfg = dataclasses.replace(cfg, gsd_m=args.gsd)
    print_config("grid", cfg)
    cfd_dir, out = pathlib.Path(args.cfd), pathlib.Path(args.out)
    run = read_cfd_run(cfd_dir)
    cases = [c for c in run["cases"] if args.direction is None or float(c["direction_deg"]) == args.direction]
    if not cases:
        raise InputDataError(f"{cfd_dir / 'cfd.json'}: no case for the direction {args.direction}")
    rows = ratio_rasters(cfd_dir, cases, run["buildings"], out, cfg)
    write_json(out / "grid.json", {"config": dataclasses.asdict(cfg), "rasters": rows})
    flat = [{"direction_deg": r["direction_deg"], "model": r["model"],
             "kriging_loo_rmse": r["loo"][r["model"]]["rmse"],
             "linear_loo_rmse": r["loo"]["linear_interpolation"]["rmse"]} for r in rows]
    print(table(flat, ["direction_deg", "model", "kriging_loo_rmse", "linear_loo_rmse"]))
    print(f"{len(rows)} speed-ratio raster(s) at {cfg.gsd_m:g} m -> {out}")
    return 0


def register(sub) -> None:
    c = command(sub, "cfd", cmd_cfd)
    c.add_argument("buildings", help="the buildings stage's folder, a CityJSON file of closed solids, or an "
                                     "STL/OBJ/PLY whose bodies are the buildings")
    c.add_argument("--out", required=True, help="folder for one case per direction (wind_DDD/) and cfd.json")
    c.add_argument("--dtm", help="the ground's DTM (GeoTIFF): the ground height under the buildings and the "
                                 "terrain's relief")
    c.add_argument("--trees", help="tree crowns (a trees.json: crown_center, crown_radii_m per tree) as canopy drag")
    c.add_argument("--tree-mask", help="a tree mask (GeoTIFF, trees > 0) whose patches become crowns (with --dsm)")
    c.add_argument("--dsm", help="the surface heights for the crowns of --tree-mask (a ground step's dsm.tif)")
    c.add_argument("--directions", help="where the wind comes from, degrees clockwise from north, e.g. 270,0")
    c.add_argument("--cells", choices=["coarse", "base", "fine"], help="the mesh of the GCI sequence")
    c.add_argument("--iterations", type=int, help="simpleFoam's iteration cap")
    c.add_argument("--processes", type=int, help="MPI ranks")
    c.add_argument("--restart", action="store_true", help="write the cases again instead of resuming them")
    m = command(sub, "cfd-comfort", cmd_comfort)
    m.add_argument("cfd", help="the folder gsrecon cfd wrote (cfd.json and its solved cases)")
    m.add_argument("--wind", help="station CSV (direction_deg, speed_ms); default: the shipped synthetic year")
    m.add_argument("--out", required=True, help="folder for comfort.csv and comfort.json")
    m.add_argument("--records", choices=["hourly", "daily"], help="hourly means or daily maxima")
    m.add_argument("--criteria", choices=["paper", "nen8100", "lawson"],
                   help="Table 4 of the paper, NEN 8100, or Lawson LDDC")
    m.add_argument("--ortho", help="an orthophoto (GeoTIFF in the cases' CRS) under comfort.png")
    k = command(sub, "cfd-grid", cmd_grid)
    k.add_argument("cfd", help="the folder gsrecon cfd wrote")
    k.add_argument("--out", required=True, help="folder for ratio_DDD.tif and grid.json")
    k.add_argument("--direction", type=float, help="only this wind direction (default: every case)")
    k.add_argument("--gsd", type=float, help="raster cell (m), default 2")
    g = command(sub, "cfd-gci", cmd_gci, config=False)
    g.add_argument("coarse")
    g.add_argument("base")
    g.add_argument("fine")
    g.add_argument("--out", required=True, help="gci.json")
