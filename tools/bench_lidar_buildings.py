"""Buildings from real airborne lidar, scored against the file's own classes (issue #21's measures).

    python tools/bench_lidar_buildings.py [--cloud ../shared/data/detectree_swiss/lidar/lidar.laz]
        [--classes ignore,use] [--work runs/lidar_buildings] [--json docs/bench/lidar_buildings_swiss.json]
        [--set KEY=VALUE ...]

For each ``--classes`` mode, ``gsrecon buildings CLOUD --classes MODE`` runs (the ground stage first, as a
user without a ground result would), timed end to end; then :func:`gsrecon.eval.classified.score_against_classes`
scores the models against the class-6 points above 2.5 m: recall, the share of the modelled footprint
area that is vegetation, building points to model distance, per-footprint roof error (p90, median).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
GSRECON = [sys.executable, "-m", "gsrecon"]


def run_mode(cloud: pathlib.Path, out: pathlib.Path, mode: str, sets: list[str]) -> dict:
    from gsrecon.core.io.clouds import read_las
    from gsrecon.eval.classified import score_against_classes

    cmd = [*GSRECON, "buildings", str(cloud), "--out", str(out), "--classes", mode, "-q"]
    for s in sets:
        cmd += ["--set", s]
    t = time.perf_counter()
    rc = subprocess.run(cmd, cwd=ROOT).returncode
    seconds = time.perf_counter() - t
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
    las = read_las(cloud)
    score = score_against_classes(out, las.xyz, las.fields["classification"])
    stages = {k: round(v, 2) for k, v in report.get("seconds", {}).items()}
    models = score["models"]
    return {"mode": mode, "exit_code": rc, "seconds": round(seconds, 1), "stages_s": stages,
            "classes": report.get("classes"), "candidates": report.get("buildings"), "score": score,
            "buildings_per_s": round(models / stages["models"], 2) if stages.get("models") else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "data" / "detectree_swiss" / "lidar" / "lidar.laz")
    ap.add_argument("--classes", default="ignore,use")
    ap.add_argument("--work", type=pathlib.Path, default=ROOT / "runs" / "lidar_buildings")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    rows = []
    for mode in args.classes.split(","):
        row = run_mode(args.cloud.resolve(), (args.work / mode).resolve(), mode, args.set)
        s = row["score"]
        print(f"classes {mode}: {s['models']} models in {row['seconds']} s ({row['buildings_per_s']} buildings/s "
              f"modelling); recall {s['recall']:.3f}, vegetation area {s['vegetation_area_share']:.3f}, "
              f"distance median {s['distance_median_m']} m (p90 {s['distance_p90_m']}), roof error p90 median "
              f"{s['roof_error_p90_median_m']} m", flush=True)
        rows.append(row)
    if args.json:
        args.json.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                     "threads": os.environ.get("GSRECON_NUM_THREADS")},
                                         "cloud": str(args.cloud), "set": args.set, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
