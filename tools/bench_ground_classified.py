"""The ground filter on a cloud its provider classified, scored against the provider's own class 2.

    python tools/bench_ground_classified.py [--cloud ../shared/data/detectree_swiss/lidar/lidar.laz]
        [--work runs/ground_classified] [--set KEY=VALUE ...] [--json docs/bench/ground_swiss.json]

``gsrecon ground CLOUD --classes ignore`` (the filter, as on a cloud without classes), then the
Sithole–Vosselman errors and kappa of its ground against the file's class 2 (:func:`gsrecon.eval.ground.filter_errors`),
and for each of the file's classes the share of its points the filter took as ground, with their height above
the provider's ground (the DTM of its class 2, :func:`gsrecon.geom.ground.ground_from_classes`).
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

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cloud", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "data" / "detectree_swiss" / "lidar" / "lidar.laz")
    ap.add_argument("--work", type=pathlib.Path, default=ROOT / "runs" / "ground_classified")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)

    from gsrecon.core.io.clouds import read_las
    from gsrecon.eval.ground import filter_errors
    from gsrecon.geom import raster as R
    from gsrecon.geom.ground import ground_from_classes

    out = args.work.resolve()
    cmd = [sys.executable, "-m", "gsrecon", "ground", str(args.cloud.resolve()), "--out", str(out), "--classes",
           "ignore", "-q"]
    for s in args.set:
        cmd += ["--set", s]
    t = time.perf_counter()
    if subprocess.run(cmd, cwd=ROOT).returncode:
        return 1
    seconds = time.perf_counter() - t
    src = read_las(args.cloud)
    cls = src.fields["classification"]
    pred = read_las(out / "ground.las").fields["classification"] == 2
    e = filter_errors(pred, cls == 2)
    ref = ground_from_classes(src.xyz, cls)
    height = src.xyz[:, 2] - R.sample_bilinear(ref.dtm, ref.grid, src.xyz[:, :2])
    per_class = {}
    for c in np.unique(cls):
        m = cls == c
        taken = m & pred
        per_class[int(c)] = {"points": int(m.sum()), "as_ground": round(float(taken.mean() / m.mean()), 4),
                             "height_m_of_those_p50": round(float(np.median(height[taken])), 3) if taken.any() else None}
    report = json.loads((out / "report.json").read_text())
    row = {"cloud": str(args.cloud), "set": args.set, "seconds": round(seconds, 1),
           **{k: round(v, 5) if isinstance(v, float) else v for k, v in e.items()},
           "not_last_returns": report.get("not_last_returns"), "low_vegetation": report.get("low_vegetation"),
           "per_class": per_class}
    print(f"kappa {e['kappa']:.4f}, total {100 * e['total']:.2f} % (type I {100 * e['type1']:.2f} %, type II "
          f"{100 * e['type2']:.2f} %); returns taken out as not last: {row['not_last_returns']}; in {seconds:.1f} s")
    for c, r in per_class.items():
        print(f"  class {c}: {r['points']} points, {100 * r['as_ground']:.1f} % as ground"
              + (f" (median {r['height_m_of_those_p50']} m above the provider's ground)" if r['as_ground'] else ""))
    if args.json:
        args.json.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                     "threads": os.environ.get("GSRECON_NUM_THREADS")},
                                         **row}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
