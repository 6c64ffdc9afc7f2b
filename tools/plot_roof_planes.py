"""Roof planes of a synthetic town beside the model's, building by building, for inspection: each face in plan,
numbered with its slope/azimuth (degrees), those without a match (``eval.buildings.plane_matches``: normal
within 10°, offset within 0.5 m, plan IoU ≥ 0.5) outlined in red.

    python tools/plot_roof_planes.py PRED_DIR TOWN_DIR [--building GT_ID ...] [--worst 4]
        [--out roof_planes.png]

``PRED_DIR``: a ``gsrecon buildings`` output (``planes.json``, ``footprints.geojson``); ``TOWN_DIR``: the town
``gsrecon synth`` wrote (its ``gt/``). Without ``--building``, the ``--worst`` buildings by roof-plane F1.
"""

from __future__ import annotations

import argparse
import math
import pathlib


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pred", type=pathlib.Path)
    p.add_argument("town", type=pathlib.Path)
    p.add_argument("--building", action="append", default=[], metavar="GT_ID")
    p.add_argument("--worst", type=int, default=4)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("roof_planes.png"))
    args = p.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gsrecon.core.io import read_json
    from gsrecon.eval.buildings import _polygon, evaluate_buildings, plane_matches

    rows = evaluate_buildings(args.pred, args.town)["buildings"]
    if args.building:
        rows = [r for r in rows if r["gt"] in args.building]
    else:
        rows = sorted(rows, key=lambda r: r["f1"])[:args.worst]
    if not rows:
        print("no building to draw")
        return 1
    gt_dir = args.town / "gt" if (args.town / "gt").is_dir() else args.town
    truth = read_json(gt_dir / "planes.json")["planes"]
    model = read_json(args.pred / "planes.json")["planes"]
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 5.5 * len(rows)), squeeze=False)
    for (left, right), r in zip(axes, rows):
        gt = [q for q in truth if q["building_id"] == r["gt"]]
        pr = [q for q in model if q["building_id"] == r["pred"]]
        for ax, planes, other, is_model in ((left, gt, pr, False), (right, pr, gt, True)):
            for i, q in enumerate(planes):
                m = plane_matches([q], other) if is_model else plane_matches(other, [q])
                hit = m["correct"] if is_model else m["gt_matched"]
                poly = _polygon(q["polygon"])
                for g in getattr(poly, "geoms", [poly]):
                    ax.fill(*g.exterior.xy, alpha=0.35, color=plt.cm.tab20(i % 20),
                            ec="k" if hit else "r", lw=0.8 if hit else 2.5)
                n = q["normal"]
                c = poly.representative_point()
                ax.text(c.x, c.y, f"{i}\n{math.degrees(math.acos(min(1.0, abs(n[2])))):.0f}/"
                                  f"{math.degrees(math.atan2(n[1], n[0])):.0f}", fontsize=7, ha="center")
            ax.set_aspect("equal")
        left.set_title(f"truth {r['gt']}: {len(gt)} planes")
        right.set_title(f"model {r['pred']}: {len(pr)} planes, F1 {r['f1']:.2f} (red: no match)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=70, bbox_inches="tight")
    print(f"{len(rows)} building(s) -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
