"""ISPRS filter-test benchmark: the CSF package with its defaults vs gsrecon's ground filter.

    python tools/bench_ground_isprs.py ../shared/data/isprs_filtertest [--json docs/bench/ground_isprs.json]
    python tools/bench_ground_isprs.py --throughput 1,3,10   # million-point synthetic clouds, points/s

Per sample and in the mean: type I (ground rejected), type II (object accepted), total error and
Cohen's kappa (Sithole & Vosselman 2004). Reference class 2 = ground, everything else = object.
Both filters run on the same machine in the same process, one after the other.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from gsrecon.core.io.clouds import read_las  # noqa: E402
from gsrecon.core.runtime import num_threads  # noqa: E402
from gsrecon.geom.ground import csf_ground, filter_errors, ground_filter  # noqa: E402


def _fmt(e: dict) -> str:
    return f"{100 * e['type1']:6.2f} {100 * e['type2']:6.2f} {100 * e['total']:6.2f} {e['kappa']:6.3f}"


def isprs(folder: pathlib.Path) -> dict:
    files = sorted(folder.glob("samp*.la[sz]"))
    if not files:
        raise SystemExit(f"{folder}: no samp*.laz files")
    rows = []
    print(f"{'sample':8s} {'points':>7s} | {'CSF defaults: I':>15s} {'II':>6s} {'total':>6s} {'kappa':>6s} "
          f"{'s':>5s} | {'gsrecon: I':>10s} {'II':>6s} {'total':>6s} {'kappa':>6s} {'s':>5s}")
    for f in files:
        cloud = read_las(f)
        ref = cloud.fields["classification"] == 2
        t = time.perf_counter()
        base = filter_errors(csf_ground(cloud.xyz, package_classification=True), ref)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        res = ground_filter(cloud.xyz)
        to = time.perf_counter() - t
        ours = filter_errors(res.ground, ref)
        name = f.name.split("-")[0].split(".")[0]
        rows.append({"sample": name, "points": len(ref), "csf_defaults": {**base, "seconds": tb},
                     "gsrecon": {**ours, "seconds": to}, "parameters": res.summary()["parameters"]})
        print(f"{name:8s} {len(ref):7d} | {_fmt(base):>36s} {tb:5.1f} | {_fmt(ours):>31s} {to:5.1f}", flush=True)
    mean = {k: {m: float(np.mean([r[k][m] for r in rows])) for m in ("type1", "type2", "total", "kappa", "seconds")}
            for k in ("csf_defaults", "gsrecon")}
    print(f"{'mean':8s} {'':7s} | {_fmt(mean['csf_defaults']):>36s} {mean['csf_defaults']['seconds']:5.1f} | "
          f"{_fmt(mean['gsrecon']):>31s} {mean['gsrecon']['seconds']:5.1f}")
    worst = max(rows, key=lambda r: r["gsrecon"]["total"])
    print(f"worst gsrecon sample: {worst['sample']} {100 * worst['gsrecon']['total']:.2f} %")
    return {"samples": rows, "mean": mean, "worst": {"sample": worst["sample"], "total": worst["gsrecon"]["total"]}}


def _synthetic(n: int, density: float) -> tuple[np.ndarray, np.ndarray]:
    """A sloped, rolling terrain with 12 m box buildings (8 m tall) on a 40 m lattice; truth = ground."""
    rng = np.random.default_rng(0)
    side = float(np.sqrt(n / density))
    xy = rng.uniform(0, side, (n, 2))
    z = 0.08 * xy[:, 0] + 3 * np.sin(xy[:, 1] / 60) + rng.normal(0, 0.05, n)
    roof = ((xy[:, 0] % 40) < 12) & ((xy[:, 1] % 40) < 12)
    return np.column_stack([xy, z + np.where(roof, 8.0, 0.0)]), ~roof


def throughput(millions: list[float], densities: list[float]) -> list[dict]:
    """Points per second of the whole ground filter (CSF and our passes) on synthetic clouds."""
    out = []
    for density in densities:
        for m in millions:
            n = int(m * 1e6)
            xyz, truth = _synthetic(n, density)
            t = time.perf_counter()
            res = ground_filter(xyz)
            dt = time.perf_counter() - t
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            e = filter_errors(res.ground, truth)
            out.append({"points": n, "density_per_m2": density, "seconds": dt, "points_per_s": n / dt,
                        "peak_rss_mb": rss, "total_error": e["total"], "stage_seconds": res.seconds})
            print(f"{n:>9d} points at {density:g}/m2  {dt:6.1f} s  {n / dt / 1e6:5.2f} M points/s  "
                  f"peak RSS {rss:6.0f} MB  total error {100 * e['total']:.2f} %  "
                  f"stages {({k: round(v, 1) for k, v in res.seconds.items()})}", flush=True)
            del xyz, truth, res
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", help="folder with the ISPRS samp*.laz files")
    ap.add_argument("--throughput", help="comma-separated cloud sizes in millions of points")
    ap.add_argument("--densities", default="10", help="points per m2 of the throughput clouds")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args()
    result = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpus": os.cpu_count(), "threads": num_threads()}}
    if args.folder:
        result["isprs"] = isprs(pathlib.Path(args.folder))
    if args.throughput:
        result["throughput"] = throughput([float(v) for v in args.throughput.split(",")],
                                          [float(v) for v in args.densities.split(",")])
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
