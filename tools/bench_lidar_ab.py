"""Buildings/s on real lidar, two or more source trees alternated round by round (the machine's speed drifts
from hour to hour: only runs interleaved in one sitting compare).

    git archive BASE | tar -x -C /tmp/base
    python tools/bench_lidar_ab.py --tree base=/tmp/base --tree new=. --rounds 5 \\
        [--cloud ../shared/data/detectree_swiss/lidar/lidar.laz] [--json docs/bench/buildings_speed_swiss_ab.json]

Each round runs ``tools/bench_lidar_buildings.py`` of each tree in turn (its ``gsrecon`` first on
``PYTHONPATH``, this interpreter, the environment's ``GSRECON_NUM_THREADS``), both class modes; the JSON
keeps every round's buildings/s, modelling seconds and measures, and the medians per tree and mode.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", required=True, metavar="NAME=DIR")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--cloud", type=pathlib.Path,
                    default=ROOT.parent / "shared" / "data" / "detectree_swiss" / "lidar" / "lidar.laz")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    trees = {}
    for t in args.tree:
        name, _, path = t.partition("=")
        d = pathlib.Path(path).resolve()
        if not name or not (d / "tools" / "bench_lidar_buildings.py").is_file():
            sys.exit(f"--tree {t}: give NAME=DIR, DIR a gsrecon source tree (no tools/bench_lidar_buildings.py there)")
        trees[name] = d
    if not args.cloud.is_file():
        sys.exit(f"{args.cloud}: no such cloud")
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for name, d in trees.items():
                out = pathlib.Path(tmp) / f"{name}_{r}.json"
                env = dict(os.environ, PYTHONPATH=str(d))
                cmd = [sys.executable, str(d / "tools" / "bench_lidar_buildings.py"), "--cloud", str(args.cloud),
                       "--work", str(pathlib.Path(tmp) / name), "--json", str(out)]
                if subprocess.run(cmd, cwd=d, env=env, stdout=subprocess.DEVNULL).returncode:
                    sys.exit(f"round {r + 1}, tree {name}: tools/bench_lidar_buildings.py failed")
                for row in json.loads(out.read_text())["rows"]:
                    rounds.append({"round": r + 1, "tree": name, "mode": row["mode"],
                                   "buildings_per_s": row["buildings_per_s"],
                                   "models_s": row["stages_s"].get("models"), "score": row["score"]})
                    print(f"round {r + 1} {name:>10} {row['mode']:>6}: {row['buildings_per_s']} buildings/s", flush=True)
    medians = {f"{n} {m}": statistics.median(x["buildings_per_s"] for x in rounds if x["tree"] == n and x["mode"] == m)
               for n in trees for m in sorted({x["mode"] for x in rounds})}
    for k, v in medians.items():
        print(f"median {k}: {v} buildings/s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"command": " ".join(sys.argv), "threads": os.environ.get("GSRECON_NUM_THREADS"),
                                         "trees": {n: str(d) for n, d in trees.items()}, "rounds": rounds,
                                         "medians": medians}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
