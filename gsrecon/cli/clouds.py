"""The cloud stages: ``ground`` and ``buildings``."""

from __future__ import annotations

import dataclasses

from gsrecon.cli.common import command, flag_values, run_stage, stage_config
from gsrecon.core.errors import ConfigError
from gsrecon.geom.buildings import LOD_OF, LODS


CRS_HELP = ("the CRS to work in, e.g. EPSG:2056: given to inputs that name none, the others reprojected "
            "(default: the inputs' own, which must agree)")


def cmd_ground(args) -> int:
    cfg = stage_config(args, "ground", values=flag_values(args, "classes"))
    run_stage("ground", {"cloud": args.cloud, "crs": args.crs}, args.out, cfg)
    return 0


def cmd_buildings(args) -> int:
    cfg = stage_config(args, "buildings", values=flag_values(args, "classes"))
    method = args.method
    if args.lod:
        implied = "lines" if args.lod == "1.3" and args.ortho else LODS[args.lod]
        if method and LOD_OF[method] != args.lod:
            raise ConfigError(f"--method {method} builds LoD{LOD_OF[method]}, not the --lod {args.lod} asked for")
        method = method or implied
    if method:
        cfg = dataclasses.replace(cfg, method=method)
    # without --ground the ground stage runs first, with the ground section of --config
    ground_cfg = None if args.ground else stage_config(args, "ground") if args.config else None
    inputs = {"cloud": args.cloud, "crs": args.crs, "ground": args.ground, "tree_mask": args.tree_mask,
              "tree_mask_grid": args.tree_mask_grid, "ortho": args.ortho, "ortho_grid": args.ortho_grid,
              "footprints": args.footprints, "footprint_id": args.footprint_id}
    report = run_stage("buildings", inputs, args.out, cfg, ground_cfg=ground_cfg)
    return 0 if not report.failed else 1


def register(sub) -> None:
    gr = command(sub, "ground", cmd_ground)
    gr.add_argument("cloud", help=".las, .laz or .ply")
    gr.add_argument("--out", required=True, help="folder for ground.las, dtm.tif, report.json/.md")
    gr.add_argument("--crs", help=CRS_HELP)
    gr.add_argument("--classes", choices=["auto", "use", "ignore"],
                    help="the cloud's class 2 (ground): auto takes it when at least 1 %% of the points carry it "
                         "(the default), use requires it, ignore runs the ground filter")

    bu = command(sub, "buildings", cmd_buildings)
    bu.add_argument("cloud", help=".las, .laz or .ply in a projected metric frame")
    bu.add_argument("--out", required=True, help="folder for buildings.city.json/.obj/.stl, footprints.geojson, ...")
    bu.add_argument("--ground", help="the cloud's ground result (a folder written by gsrecon ground); without it "
                                     "the ground stage runs first, into OUT/ground")
    bu.add_argument("--tree-mask", help="tree mask raster (GeoTIFF, or PNG with a JSON grid sidecar)")
    bu.add_argument("--tree-mask-grid", help="the PNG mask's grid JSON (default: MASK.json)")
    bu.add_argument("--ortho", help="orthophoto in the cloud's frame (GeoTIFF, or an image with a JSON grid "
                                    "sidecar): the lines method reads roof lines from it")
    bu.add_argument("--ortho-grid", help="the orthophoto image's grid JSON (default: ORTHO.json)")
    bu.add_argument("--crs", help=CRS_HELP)
    bu.add_argument("--lod", choices=["1.2", "1.3", "2.2"],
                    help="level of detail: 1.2 boxes, 1.3 stepped blocks (lines with --ortho, else planes), "
                         "2.2 sloped roofs (default)")
    bu.add_argument("--method", choices=list(LOD_OF),
                    help="boxes (LoD1.2), lines (orthophoto roof lines, LoD1.3), planes (roof-plane outlines, "
                         "LoD1.3), lod22 (roof-plane partition, LoD2.2; the default)")
    bu.add_argument("--footprints", help="the user's building footprints (GeoJSON, GeoPackage, Shapefile, ...) in "
                                         "the cloud's CRS: each gets a model within it, or a reason why not")
    bu.add_argument("--footprint-id", default="id", help="the footprints' id field, kept in CityJSON (default: id)")
    bu.add_argument("--classes", choices=["auto", "use", "ignore"],
                    help="the cloud's ASPRS classes (6 building, 3-5 vegetation): auto uses them when they are "
                         "plausible (the default), use requires them, ignore tells trees from roofs by the "
                         "points alone")
