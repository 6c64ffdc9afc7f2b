"""``gsrecon run`` (the pipeline in one run folder) and ``gsrecon stages`` (the stage table)."""

from __future__ import annotations

import pathlib
import time

from gsrecon.cli.common import command, print_config, table
from gsrecon.core.config import merge, parse_overrides
from gsrecon.core.io import read_json
from gsrecon.core.run_folder import RUN_TABLE
from gsrecon.pipeline.run import FINISHED, STEPS, load_run_config, run


def cmd_run(args) -> int:
    overrides = parse_overrides(args.set)
    given = {k: getattr(args, k) for k in ("images", "gcps", "lidar", "tls", "pairs", "ortho", "crs")
             if getattr(args, k)}
    if given:
        overrides = merge(overrides, {"input": given})
    cfg = load_run_config(args.config, overrides)
    print_config("run", cfg)
    t0 = time.perf_counter()
    rows = run(cfg, args.out)
    print(table(rows, ["stage", "status", "seconds", "what"]))
    print(f"results in {pathlib.Path(args.out).resolve()}  ({time.perf_counter() - t0:.0f} s)")
    done = {r["stage"] for r in rows if r.get("status") in FINISHED}
    out = pathlib.Path(args.out)
    if cfg.targets:
        targets = read_json(out / RUN_TABLE)["targets"]
        print(table([{**t, "met": "met" if t["met"] else "NOT MET"} for t in targets],
                    ["target", "measured", "met", "note"]))
        missed = [t["target"] for t in targets if not t["met"]]
        print(f"quality targets: {len(targets) - len(missed)}/{len(targets)} met"
              + (f"; NOT MET: {', '.join(missed)}" if missed else ""))
    if "report" in done:
        print(f"report: {(out / 'report' / 'index.html').resolve()}  (opens from disk)")
    if "viewer" in done:
        print(f"viewer: {(out / 'viewer').resolve()}  (serve it: gsrecon serve {out / 'viewer'} --port 8000, "
              f"then open http://127.0.0.1:8000/)")
    failed = [r for r in rows if str(r.get("status", "")).startswith(("FAILED", "failed"))]
    return 1 if failed else 0


def cmd_stages(args) -> int:
    rows = []
    for step in STEPS:
        e = step.entry
        rows.append({"stage": step.name, "built": "yes" if e.built else f"not yet ({e.issue})",
                     "runs": e.name, "config": step.section or "-",
                     "inputs": ",".join(e.inputs) or "-", "outputs": ",".join(e.outputs) or "-", "what": step.what})
    print(table(rows, ["stage", "built", "runs", "config", "inputs", "outputs", "what"]))
    return 0


def register(sub) -> None:
    r = command(sub, "run", cmd_run)
    r.add_argument("--out", required=True, help="run folder, e.g. runs/demo")
    data = r.add_argument_group("the user's data (without any: the synthetic town)")
    data.add_argument("--images", help="folder of photos (georeferenced by their EXIF/XMP GPS or --gcps)")
    data.add_argument("--gcps", help="ground control points (OpenDroneMap gcp_list.txt)")
    data.add_argument("--lidar", help="airborne lidar (LAS/LAZ/PLY): ground and buildings")
    data.add_argument("--tls", help="terrestrial scan (LAS/LAZ/PLY): registered onto the UAV cloud or the lidar")
    data.add_argument("--pairs", help="homonymous points of the scan and the UAV cloud (CSV), for a scan in its "
                                      "own frame")
    data.add_argument("--ortho", help="orthophoto (GeoTIFF) for the tree mask")
    data.add_argument("--crs", help="CRS to work in, e.g. EPSG:2056 (default: the lidar's, else the photos' UTM zone)")
    command(sub, "stages", cmd_stages, config=False)
