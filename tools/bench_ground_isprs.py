"""ISPRS filter-test benchmark: the CSF package with its defaults vs gsrecon's ground filter.

    python tools/bench_ground_isprs.py ../shared/data/isprs_filtertest [--json docs/bench/ground_isprs.json]
    python tools/bench_ground_isprs.py --throughput 1,3,10 --densities 10,40 --terrains gentle,steep
                                                             # million-point synthetic clouds, points/s

Per sample and in the mean: type I (ground rejected), type II (object accepted), total error and
Cohen's kappa (Sithole & Vosselman 2004). Reference class 2 = ground, everything else = object.
Both filters run on the same machine in the same process, one after the other.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from gsrecon.core.io.clouds import read_las  # noqa: E402
from gsrecon.core.runtime import num_threads  # noqa: E402
from gsrecon.eval.ground import filter_errors  # noqa: E402
from gsrecon.geom.ground import csf_ground, ground_filter  # noqa: E402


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


def _synthetic(n: int, density: float, terrain: str = "gentle") -> tuple[np.ndarray, np.ndarray]:
    """Rolling terrain with 12 m box buildings (8 m tall) on a 40 m lattice; truth = ground. ``gentle``:
    an 8 % slope and a 3 m swell; ``steep``: terraces on top of that, 4 m risers over 5 m every 25 m
    (26 % overall, 80 % on the risers), as the steep town of the tests."""
    rng = np.random.default_rng(0)
    side = float(np.sqrt(n / density))
    xy = rng.uniform(0, side, (n, 2))
    z = 0.08 * xy[:, 0] + 3 * np.sin(xy[:, 1] / 60) + rng.normal(0, 0.05, n)
    if terrain == "steep":
        z += 0.02 * xy[:, 0] + 4.0 * (np.floor(xy[:, 0] / 25.0) + np.clip((xy[:, 0] % 25.0 - 20.0) / 5.0, 0, 1))
    roof = ((xy[:, 0] % 40) < 12) & ((xy[:, 1] % 40) < 12)
    return np.column_stack([xy, z + np.where(roof, 8.0, 0.0)]), ~roof


def _memory_mb() -> dict:
    """Current and peak resident set of this process (Linux /proc), MB."""
    status = pathlib.Path("/proc/self/status").read_text().splitlines()
    val = {line.split(":")[0]: int(line.split()[1]) / 1024 for line in status if line.startswith(("VmRSS", "VmHWM"))}
    return {"rss": val.get("VmRSS", float("nan")), "peak": val.get("VmHWM", float("nan"))}


def _one_case(n: int, density: float, terrain: str) -> dict:
    xyz, truth = _synthetic(n, density, terrain)
    try:                                    # reset the peak so that it measures the filter alone
        pathlib.Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    before = _memory_mb()
    t = time.perf_counter()
    res = ground_filter(xyz)
    dt = time.perf_counter() - t
    after = _memory_mb()
    e = filter_errors(res.ground, truth)
    return {"points": n, "density_per_m2": density, "terrain": terrain, "seconds": dt, "points_per_s": n / dt,
            "rss_before_mb": before["rss"], "peak_rss_mb": after["peak"], "total_error": e["total"],
            "stage_seconds": res.seconds, "changed_per_step": res.changed}


def throughput(millions: list[float], densities: list[float], terrains: list[str], repeat: int = 1) -> list[dict]:
    """Points per second of the whole ground filter (CSF and our passes) on synthetic clouds, each
    case in a fresh process so that its peak memory is its own; ``repeat`` runs per case, reported by
    their median time (the row of the median run, with every run's seconds)."""
    import subprocess

    out = []
    for terrain, density, m in ((t, d, m) for t in terrains for d in densities for m in millions):
        n = int(m * 1e6)
        runs = []
        for _ in range(repeat):
            run = subprocess.run([sys.executable, __file__, "--case", f"{n},{density},{terrain}"], check=True,
                                 capture_output=True, text=True)
            runs.append(json.loads(run.stdout.strip().splitlines()[-1]))
        runs.sort(key=lambda r: r["seconds"])
        row = {**runs[len(runs) // 2], "runs_seconds": [r["seconds"] for r in runs]}
        out.append(row)
        print(f"{terrain:6s} {n:>9d} points at {density:g}/m2  {row['seconds']:6.1f} s (median of {repeat})  "
              f"{row['points_per_s'] / 1e6:5.2f} M points/s  "
              f"peak RSS {row['peak_rss_mb']:6.0f} MB (before {row['rss_before_mb']:5.0f})  "
              f"total error {100 * row['total_error']:.2f} %  "
              f"stages {({k: round(v, 1) for k, v in row['stage_seconds'].items()})}", flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", nargs="?", help="folder with the ISPRS samp*.laz files")
    ap.add_argument("--throughput", help="comma-separated cloud sizes in millions of points")
    ap.add_argument("--densities", default="10", help="points per m2 of the throughput clouds")
    ap.add_argument("--terrains", default="gentle", help="gentle and/or steep (comma-separated)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per throughput case (the median is reported)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--case", help=argparse.SUPPRESS)       # N,DENSITY: one throughput case, JSON on stdout
    args = ap.parse_args()
    if args.case:
        n, density, terrain = args.case.split(",")
        with contextlib.redirect_stdout(sys.stderr):
            row = _one_case(int(n), float(density), terrain)
        print(json.dumps(row))
        return 0
    result = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                          "cpus": os.cpu_count(), "threads": num_threads()}}
    if args.folder:
        result["isprs"] = isprs(pathlib.Path(args.folder))
    if args.throughput:
        result["throughput"] = throughput([float(v) for v in args.throughput.split(",")],
                                          [float(v) for v in args.densities.split(",")], args.terrains.split(","),
                                          args.repeat)
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
