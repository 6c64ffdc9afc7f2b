"""Where the wrong roof planes of a building benchmark lie: over the towns' true tree crowns or not.

    python tools/bench_buildings.py --seeds 501-520 --work W --no-mask [--set vegetation.crown_on=0]
    python tools/plane_crowns.py --work W --seeds 501-520 [--tag lod22_nomask]

For each town and condition (clean, degraded) that ``tools/bench_buildings.py`` wrote into W, every predicted
roof plane (``planes.json``) is matched to the true planes as the benchmark matches them
(:func:`gsrecon.eval.buildings.plane_matches`), and the share of its polygon over a true crown is measured (a
crown: a disk of its largest horizontal radius around its centre, from the town's ``gt/trees.json``). Prints
how many planes are right and wrong, and how the wrong and the right ones spread over the crown share.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import shapely

from bench_buildings import seeds_arg

BINS = [0.0, 0.01, 0.25, 0.5, 0.75, 1.01]


def crowns_of(town: pathlib.Path):
    trees = json.loads((town / "gt" / "trees.json").read_text())["trees"]
    disks = [shapely.Point(t["crown_center"][:2]).buffer(max(t["crown_radii_m"][:2])) for t in trees]
    return shapely.union_all(disks) if disks else shapely.Polygon()


def plane_rows(work: pathlib.Path, seeds: list[int], tag: str, preset: str = "tiny") -> list[dict]:
    from gsrecon.eval.buildings import plane_matches

    rows = []
    for seed in seeds:
        town = work / f"{preset}_s{seed}"
        gt = json.loads((town / "gt" / "planes.json").read_text())["planes"]
        crowns = crowns_of(town)
        for kind in ("clean", "degraded"):
            out = work / f"out_s{seed}_{tag}_{kind}" / "planes.json"
            for p in json.loads(out.read_text())["planes"]:
                poly = shapely.Polygon(np.asarray(p["polygon"])[:, :2])
                rows.append({"seed": seed, "kind": kind, "right": plane_matches([p], gt)["correct"] == 1,
                             "area_m2": poly.area, "crown_share": poly.intersection(crowns).area / max(poly.area, 1e-9)})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=pathlib.Path, required=True)
    ap.add_argument("--seeds", type=seeds_arg, required=True)
    ap.add_argument("--tag", default="lod22_nomask", help="the benchmark's run tag: METHOD[_nomask][_classes]")
    args = ap.parse_args(argv)
    rows = plane_rows(args.work, args.seeds, args.tag)
    wrong = [r for r in rows if not r["right"]]
    right = [r for r in rows if r["right"]]
    over = sum(r["crown_share"] > 0.5 for r in wrong)
    print(f"{len(rows)} predicted roof planes: {len(right)} right, {len(wrong)} wrong, {over} of the wrong ones "
          f"more than half over a crown")
    labels = ["0", "0-0.25", "0.25-0.5", "0.5-0.75", "0.75-1"]
    for name, group in (("wrong", wrong), ("right", right)):
        counts = np.histogram([r["crown_share"] for r in group], bins=BINS)[0]
        print(f"{name} planes by crown share: " + ", ".join(f"{lab}: {c}" for lab, c in zip(labels, counts)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
