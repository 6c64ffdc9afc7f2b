"""The point rule (:func:`gsrecon.geom.vegetation.point_vegetation`) against a classified cloud's own classes.

    python tools/bench_point_rule.py CLOUD [CLOUD ...] [--set KEY=VALUE ...] [--json J]

For each cloud (LAS/LAZ with ASPRS classes and return numbers): the points 2.5 m or more above a DTM of its
class-2 points (:func:`gsrecon.eval.classified.class_heights`, the file's own ground, so the figures do not
depend on the ground filter), classes 6 (building) and 3–5 (vegetation), go through the rule as the
buildings stage runs it where the classes are not used (with the return numbers). Printed and written:
the share of building points the rule calls vegetation (a roof loses them), the share of vegetation points
it keeps (they may make roofs), and the share of multiple returns among the vegetation points (how far
the laser went in). ``--set`` overrides a ``VegetationConfig`` field (``max_roughness_m=0.12``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def score_cloud(path: pathlib.Path, cfg, min_height_m: float = 2.5) -> dict:
    from gsrecon.core.errors import InputDataError
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.eval.classified import BUILDING, VEGETATION, class_heights
    from gsrecon.geom.vegetation import point_vegetation, records_returns

    cloud = read_cloud(path)
    cls = cloud.fields.get("classification")
    nr = cloud.fields.get("number_of_returns")
    if cls is None:
        raise InputDataError(f"{path}: no classification field: the rule cannot be scored")
    cls = np.asarray(cls)
    h = class_heights(cloud.xyz, cls)
    building, vegetation = np.isin(cls, BUILDING), np.isin(cls, VEGETATION)
    tall = np.flatnonzero((h >= min_height_m) & (building | vegetation))
    veg = point_vegetation(cloud.xyz[tall], cfg, number_of_returns=None if nr is None else np.asarray(nr)[tall],
                           recorded=records_returns(nr))
    b, v = building[tall], vegetation[tall]
    multi = None if nr is None else float((np.asarray(nr)[tall][v] > 1).mean()) if v.any() else None
    return {"cloud": str(path), "points": int(len(tall)), "building": int(b.sum()), "vegetation": int(v.sum()),
            "building_taken": float(veg[b].mean()) if b.any() else None,
            "vegetation_kept": float((~veg[v]).mean()) if v.any() else None,
            "vegetation_multiple_returns": multi}


def main(argv=None) -> int:
    from gsrecon.core.config import load_config
    from gsrecon.geom.vegetation import VegetationConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clouds", nargs="+", type=pathlib.Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="VegetationConfig override")
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    cfg = load_config(VegetationConfig, overrides=args.set)
    rows = []
    for path in args.clouds:
        r = score_cloud(path, cfg)
        rows.append(r)
        multi = "n/a" if r["vegetation_multiple_returns"] is None else f"{r['vegetation_multiple_returns']:.3f}"
        print(f"{path}: {r['building']} building points, {r['building_taken']:.3f} taken for vegetation; "
              f"{r['vegetation']} vegetation points, {r['vegetation_kept']:.3f} kept; multiple returns "
              f"among them {multi}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": platform.platform(), "set": args.set, "rows": rows}, indent=1)
                             + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
