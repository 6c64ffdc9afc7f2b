"""LoD2.2 roofs on real airborne-lidar roofs: the RoofN3D demo sample (pyramid, saddleback, two-sided
hip roofs; roof points only, with per-point face labels for the pyramid and hip roofs).

    python tools/bench_roofn3d.py ../shared/data/roofn3d_demo [--json docs/bench/roofn3d.json]

Per roof: the footprint is the regularised outline of its points (the candidates' hull), the base 3 m
under its lowest point (RoofN3D holds no ground), then ``geom.buildings.lod22_solid`` with the default
configuration. Measured: a valid solid or not, the roof faces of the model against the roof type's count
(pyramid 4, saddleback 2, two-sided hip 4), the RMSE of the points to the model, and, where RoofN3D labels
the faces, the share of points on the model face that the best one-to-one match of faces assigns them to
(over the points of the type's faces — RoofN3D's labels hold one more, sparse class, left out).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform

import numpy as np

EXPECTED = {"Pyramid_roof": 4, "Saddleback_roof": 2, "Two-sided_hip_roof": 4}


def roof_footprint(xyz: np.ndarray):
    from gsrecon.geom.candidates import CandidateConfig, cluster_candidates
    from gsrecon.geom.footprint import regularize

    cands = cluster_candidates(xyz, np.full(len(xyz), 10.0), CandidateConfig(min_points=10, min_area_m2=1.0))
    ok = [c for c in cands if c.footprint is not None]
    if not ok:
        return None
    return regularize(max(ok, key=lambda c: len(c.index)).footprint)


def face_agreement(pred: np.ndarray, truth: np.ndarray) -> float:
    """Share of points whose model face is the one matched (Hungarian, on counts) to their true face."""
    from scipy.optimize import linear_sum_assignment

    ok = pred >= 0
    p_ids, p = np.unique(pred[ok], return_inverse=True)
    t_ids, t = np.unique(truth[ok], return_inverse=True)
    counts = np.zeros((len(p_ids), len(t_ids)))
    np.add.at(counts, (p, t), 1)
    r, c = linear_sum_assignment(-counts)
    return float(counts[r, c].sum() / len(truth))


def run_roof(path: pathlib.Path) -> dict:
    from gsrecon.core.io.cityjson import check_solid
    from gsrecon.geom.buildings import BuildingsConfig, thin_xy
    from gsrecon.geom.lod22 import lod22_solid

    xyz = np.loadtxt(path)[:, :3]
    row = {"roof": f"{path.parent.parent.name}/{path.stem}", "points": len(xyz)}
    fp = roof_footprint(xyz)
    if fp is None:
        return {**row, "status": "no footprint"}
    cfg = BuildingsConfig()
    m = lod22_solid(path.stem, fp, float(xyz[:, 2].min()) - 3.0, thin_xy(xyz, cfg.thin_cell_m), cfg.lod22, cfg.roofplanes)
    if m.solid is None:
        return {**row, "status": m.note}
    row.update(status="ok", valid=not check_solid(m.solid), roof_faces=m.solid.semantics.count("RoofSurface"),
               planes=len(m.partition.regions), rmse_m=round(m.rmse_m, 3))
    labels = path.parent.parent / "points_label" / f"{path.stem}.seg"
    if labels.exists():
        truth = np.loadtxt(labels, dtype=np.int64)
        ids, counts = np.unique(truth, return_counts=True)
        row["labels"] = {int(i): int(c) for i, c in zip(ids, counts)}
        # the roof type's faces are its most populated labels; RoofN3D's extra label (a few % of the
        # points) is left out of the score
        faces = ids[np.argsort(-counts)][:EXPECTED[path.parent.parent.name]]
        on_face = np.isin(truth, faces)
        row["face_agreement"] = round(face_agreement(m.partition.plane_of(xyz[on_face, :2]), truth[on_face]), 3)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=pathlib.Path)
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args(argv)
    rows = []
    for kind, expected in EXPECTED.items():
        for p in sorted((args.root / kind / "points").glob("*.pts")):
            r = run_roof(p)
            r["expected_faces"] = expected
            rows.append(r)
            print(json.dumps(r), flush=True)
    print("\n| roof type | roofs | LoD2.2 valid | planes = expected | face agreement (labelled) | RMSE median (m) |")
    print("|---|---|---|---|---|---|")
    summary = {}
    for kind, expected in EXPECTED.items():
        rs = [r for r in rows if r["roof"].startswith(kind + "/")]
        ok = [r for r in rs if r.get("status") == "ok"]
        agree = [r["face_agreement"] for r in ok if "face_agreement" in r]
        s = {"roofs": len(rs), "valid": sum(1 for r in ok if r["valid"]),
             "planes_as_expected": sum(1 for r in ok if r["planes"] == expected),
             "face_agreement_mean": float(np.mean(agree)) if agree else None,
             "rmse_median_m": float(np.median([r["rmse_m"] for r in ok])) if ok else None}
        summary[kind] = s
        fa = f"{s['face_agreement_mean']:.3f}" if agree else "—"
        rm = f"{s['rmse_median_m']:.3f}" if ok else "—"
        print(f"| {kind} | {s['roofs']} | {s['valid']} | {s['planes_as_expected']} | {fa} | {rm} |")
    if args.json:
        from gsrecon.core.io import write_json

        write_json(args.json, {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                               "summary": summary, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
