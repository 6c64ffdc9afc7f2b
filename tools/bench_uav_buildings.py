"""Buildings of the images-only chain, re-made from a demo run's files with settings compared side by side.

    python tools/bench_uav_buildings.py RUN [RUN ...] [--variant NAME=KEY=VALUE[,KEY=VALUE]] ...
        [--work runs/bench_uav_buildings] [--json docs/bench/uav_buildings.json]

For each ``RUN`` (a ``gsrecon run`` folder of the synthetic town: ``export/dense.ply``, ``uav-ground/``,
``segment/trees.tif``, ``synth/``) and each variant, ``gsrecon buildings`` on the dense cloud with the run's
ground and segmented tree mask, then ``gsrecon evaluate buildings`` against the town: models, roof-plane F1,
precision, recall, mean footprint IoU and roof height RMSE. Without ``--variant``: the default settings and
``vegetation.points=never`` (the point rule off); ``--variant default=`` alone runs the defaults only.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run_variant(run: pathlib.Path, sets: list[str], out: pathlib.Path) -> dict:
    cmd = [sys.executable, "-m", "gsrecon", "buildings", str(run / "export" / "dense.ply"), "--ground",
           str(run / "uav-ground"), "--tree-mask", str(run / "segment" / "trees.tif"), "--out", str(out), "-q"]
    for s in sets:
        cmd += ["--set", s]
    if subprocess.run(cmd, cwd=ROOT, capture_output=True).returncode:
        return {"error": "gsrecon buildings failed"}
    metrics = out / "metrics.json"
    if subprocess.run([sys.executable, "-m", "gsrecon", "evaluate", "buildings", "--pred", str(out), "--gt",
                       str(run / "synth"), "--out", str(metrics)], cwd=ROOT, capture_output=True).returncode:
        return {"error": "gsrecon evaluate buildings failed"}
    m = json.loads(metrics.read_text())
    rep = json.loads((out / "report.json").read_text())
    p = m["planes"]
    return {"models": rep["models"], "true_buildings": len(m["buildings"]), "f1": round(p["f1"], 4),
            "precision": round(p["precision"], 4), "recall": round(p["recall"], 4),
            "footprint_iou": round(m["mean_footprint_iou"], 4), "roof_height_rmse_m": round(m["mean_height_rmse_m"], 4)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=pathlib.Path)
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE[,KEY=VALUE]")
    ap.add_argument("--work", type=pathlib.Path, default=ROOT / "runs" / "bench_uav_buildings")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    variants = {} if args.variant else {"point rule off": ["vegetation.points=never"], "default": []}
    for v in args.variant:
        name, _, sets = v.partition("=")
        variants[name] = [s for s in sets.split(",") if s]
    rows = []
    for k, run in enumerate(args.runs):
        for name, sets in variants.items():
            r = {"run": str(run), "variant": name, "set": sets,
                 **run_variant(run.resolve(), sets, (args.work / f"{k}_{name.replace(' ', '_')}").resolve())}
            print(json.dumps(r), flush=True)
            rows.append(r)
    if args.json:
        args.json.write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
