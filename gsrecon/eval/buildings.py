"""Building models against ground truth: footprint IoU per building, roof-plane precision/recall/F1
(the form of Table 1 of uav-orthophoto-pointcloud-buildings)."""

from __future__ import annotations

import math
import pathlib

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json, require_file


def _polygon(ring):
    import shapely

    p = shapely.Polygon(np.asarray(ring, dtype=np.float64)[:, :2])
    return p if p.is_valid else p.buffer(0)


def gt_footprints(city_json) -> dict:
    """Building id -> footprint (union of its GroundSurface faces in xy) from a CityJSON file."""
    import shapely

    from gsrecon.core.io.cityjson import read_cityjson

    out = {}
    for b in read_cityjson(city_json):
        polys = [_polygon(b.vertices[f[0]]) for f, s in zip(b.faces, b.semantics) if s == "GroundSurface"]
        if polys:
            out[b.id] = shapely.union_all(polys)
    return out


def footprint_matches(pred: dict, gt: dict) -> list[dict]:
    """Each ground-truth footprint matched to the predicted one that overlaps it most."""
    rows = []
    for gid, g in gt.items():
        best, best_area = None, 0.0
        for pid, p in pred.items():
            a = p.intersection(g).area
            if a > best_area:
                best, best_area = pid, a
        iou = best_area / pred[best].union(g).area if best is not None else 0.0
        rows.append({"gt": gid, "pred": best, "iou": float(iou)})
    return rows


def plane_matches(pred: list[dict], gt: list[dict], *, angle_deg: float = 10.0, offset_m: float = 0.5,
                  iou: float = 0.5) -> dict:
    """A predicted plane is correct when a ground-truth plane is within ``angle_deg`` in normal, within
    ``offset_m`` of the predicted polygon's centroid, and overlaps it in xy with IoU >= ``iou``."""
    gpolys = [_polygon(g["polygon"]) for g in gt]
    gnorm = np.array([g["normal"] for g in gt]) if gt else np.zeros((0, 3))
    gd = np.array([g["d"] for g in gt]) if gt else np.zeros(0)
    matched_gt = np.zeros(len(gt), dtype=bool)
    correct = 0
    cos_lim = math.cos(math.radians(angle_deg))
    for p in pred:
        poly = _polygon(p["polygon"])
        c = np.asarray(p["polygon"], dtype=np.float64).mean(axis=0)
        n = np.asarray(p["normal"], dtype=np.float64)
        ok = False
        for j in range(len(gt)):
            if float(np.dot(n, gnorm[j])) < cos_lim or abs(float(np.dot(gnorm[j], c) + gd[j])) > offset_m:
                continue
            inter = poly.intersection(gpolys[j]).area
            if inter and inter / poly.union(gpolys[j]).area >= iou:
                ok = True
                matched_gt[j] = True
        correct += ok
    P = correct / len(pred) if pred else 0.0
    Rc = float(matched_gt.mean()) if gt else 0.0
    F = 2 * P * Rc / (P + Rc) if P + Rc else 0.0
    return {"predicted": len(pred), "ground_truth": len(gt), "correct": correct, "gt_matched": int(matched_gt.sum()),
            "precision": P, "recall": Rc, "f1": F,
            "thresholds": {"angle_deg": angle_deg, "offset_m": offset_m, "iou": iou}}


def evaluate_buildings(pred_dir, gt_dir) -> dict:
    """``pred_dir`` as written by ``gsrecon buildings``; ``gt_dir`` a synth folder (or its ``gt/``)."""
    import shapely

    pred_dir, gt_dir = pathlib.Path(pred_dir), pathlib.Path(gt_dir)
    if (gt_dir / "gt").is_dir():
        gt_dir = gt_dir / "gt"
    fps = read_json(require_file(pred_dir / "footprints.geojson"))
    pred_fp = {f["properties"]["id"]: shapely.geometry.shape(f["geometry"]) for f in fps.get("features", [])
               if f.get("geometry") and f["properties"].get("status") == "ok"}
    gt_fp = gt_footprints(require_file(gt_dir / "buildings.city.json"))
    if not gt_fp:
        raise InputDataError(f"{gt_dir / 'buildings.city.json'}: no building footprints")
    fm = footprint_matches(pred_fp, gt_fp)
    pred_planes = read_json(require_file(pred_dir / "planes.json"))["planes"]
    gt_planes = read_json(require_file(gt_dir / "planes.json"))["planes"]
    per_building = []
    for row in fm:
        gp = [p for p in gt_planes if p["building_id"] == row["gt"]]
        pp = [p for p in pred_planes if p["building_id"] == row["pred"]]
        per_building.append({**row, **{k: v for k, v in plane_matches(pp, gp).items() if k != "thresholds"}})
    overall = plane_matches(pred_planes, gt_planes)
    return {"buildings": per_building, "planes": overall,
            "mean_footprint_iou": float(np.mean([r["iou"] for r in fm])),
            "mean_plane_f1": float(np.mean([r["f1"] for r in per_building]))}
