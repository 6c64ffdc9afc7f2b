"""Per-building modelling time, code tree against code tree, on the same recorded buildings.

    python tools/bench_building_jobs.py record CLOUD --out JOBS.pkl [gsrecon buildings options, e.g. --classes ignore]
    python tools/bench_building_jobs.py compare JOBS.pkl [JOBS.pkl ...] --tree base=/path/to/old/checkout
        --tree new=. [--reps 3] [--json J]

``record`` runs ``gsrecon buildings CLOUD`` (with the options given after ``--out``) in this process
(``parallel.workers=1``) and keeps every
building's job (its points, footprint, base and the resolved config) as ``gsrecon.geom.buildings`` hands it
to the modeller. ``compare`` loads ``gsrecon`` from each tree side by side and models every job with each
in turn, ``--reps`` times, alternating the trees job by job (the machine's drift hits both alike); a job's
time is its fastest. It also checks that the trees give the same record for each job (status, solid
vertices and faces, attributes) and says where they do not. The pickles hold the recording tree's classes:
compare trees whose ``BuildingsConfig`` and jobs have the same fields.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import os
import pathlib
import pickle
import platform
import sys
import time

import numpy as np



def record(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_building_jobs.py record")
    ap.add_argument("cloud")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args, rest = ap.parse_known_args(argv)
    import tempfile

    import gsrecon.geom.buildings as B
    from gsrecon.cli import main as cli

    jobs, model = [], B._model

    def keep(job, cfg):
        jobs.append((job, cfg))
        return model(job, cfg)

    B._model = keep
    with tempfile.TemporaryDirectory() as tmp:
        rc = cli(["buildings", args.cloud, "--out", tmp, "-q", *rest, "--set", "parallel.workers=1"])
    B._model = model
    if rc:
        return rc
    with open(args.out, "wb") as f:
        pickle.dump(jobs, f)
    print(f"{len(jobs)} buildings of {args.cloud} -> {args.out}")
    return 0


def _load(root: pathlib.Path):
    """``gsrecon.geom.buildings`` of the tree at ``root`` (the package modules of another tree dropped)."""
    for name in [k for k in sys.modules if k == "gsrecon" or k.startswith("gsrecon.")]:
        del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        return importlib.import_module("gsrecon.geom.buildings")
    finally:
        sys.path.pop(0)


def _fingerprint(rec) -> str:
    h = hashlib.sha1(rec.status.encode())
    if rec.solid is not None:
        h.update(np.ascontiguousarray(rec.solid.vertices).tobytes())
        h.update(repr(rec.solid.faces).encode())
        h.update(repr(sorted(rec.solid.attributes.items())).encode())
    return h.hexdigest()[:16]


def compare(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bench_building_jobs.py compare")
    ap.add_argument("jobs", nargs="+", type=pathlib.Path)
    ap.add_argument("--tree", action="append", required=True, metavar="NAME=PATH")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    trees = {}
    for t in args.tree:
        name, _, path = t.partition("=")
        trees[name] = _load(pathlib.Path(path).resolve())
    files = {}
    for path in args.jobs:
        with open(path, "rb") as f:
            jobs = pickle.load(f)
        rows = []
        for job, cfg in jobs:
            times = {name: [] for name in trees}
            prints = {}
            for _ in range(args.reps):
                for name, B in trees.items():
                    t = time.perf_counter()
                    rec = B._model(job, cfg)
                    times[name].append(time.perf_counter() - t)
                    prints[name] = _fingerprint(rec)
            rows.append({"id": job.id, "points": len(job.pts), "seconds": {n: min(v) for n, v in times.items()},
                         "same": len(set(prints.values())) == 1})
        files[str(path)] = rows
        total = {n: sum(r["seconds"][n] for r in rows) for n in trees}
        differ = [r["id"] for r in rows if not r["same"]]
        print(f"{path}: {len(rows)} buildings, " + ", ".join(f"{n} {s:.2f} s" for n, s in total.items())
              + (f"; records differ: {', '.join(differ)}" if differ else "; the same records"), flush=True)
    total = {n: sum(r["seconds"][n] for rows in files.values() for r in rows) for n in trees}
    print("all: " + ", ".join(f"{n} {s:.2f} s" for n, s in total.items()))
    if args.json:
        args.json.write_text(json.dumps({"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                                     "threads": os.environ.get("GSRECON_NUM_THREADS")},
                                         "trees": {t.partition("=")[0]: t.partition("=")[2] for t in args.tree},
                                         "reps": args.reps, "total_s": total, "files": files}, indent=1) + "\n")
    return 0 if all(r["same"] for rows in files.values() for r in rows) else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in ("record", "compare"):
        print(__doc__)
        return 2
    return (record if argv[0] == "record" else compare)(argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
