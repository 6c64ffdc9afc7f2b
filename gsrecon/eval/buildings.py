"""Building models against ground truth: footprint IoU per building, roof-plane precision/recall/F1
(the form of Table 1 of uav-orthophoto-pointcloud-buildings), and the model's geometry against the true
solid: roof height RMSE (top surfaces, on a grid where both stand) and the model-to-truth surface
distance (RMSE and 95th percentile of the distances of points sampled on the model's faces)."""

from __future__ import annotations

import math
import pathlib

import numpy as np

from gsrecon.core.errors import InputDataError
from gsrecon.core.io.atomic import read_json, require_file
from gsrecon.core.io.cityjson import read_cityjson, solid_to_trimesh


def _polygon(ring):
    import shapely

    p = shapely.Polygon(np.asarray(ring, dtype=np.float64)[:, :2])
    return p if p.is_valid else p.buffer(0)


def gt_footprints(city_json) -> dict:
    """Building id -> footprint (union of its GroundSurface faces in xy) from a CityJSON file."""
    import shapely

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


def _raycasting(mesh, origin: np.ndarray):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((mesh.vertices - origin).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    return scene


def _top_z(scene, xy: np.ndarray, z_from: float) -> np.ndarray:
    """The first surface hit straight down from ``z_from`` over each ``xy`` (NaN: none)."""
    import open3d as o3d

    rays = np.zeros((len(xy), 6), dtype=np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, z_from, -1.0
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return np.where(np.isfinite(t), z_from - t, np.nan)


def geometry_metrics(pred_mesh, gt_mesh, *, cell_m: float = 0.5, samples_per_m2: float = 4.0,
                     seed: int = 0) -> dict:
    """Roof height RMSE over the ``cell_m`` grid points both solids stand on, and the distances of points
    sampled on the predicted solid's faces (``samples_per_m2``) to the true solid's surface."""
    import open3d as o3d
    import trimesh

    origin = gt_mesh.vertices.mean(axis=0)          # float32 inside open3d: work near the origin
    gt_scene = _raycasting(gt_mesh, origin)
    pred_scene = _raycasting(pred_mesh, origin)
    lo = np.minimum(pred_mesh.bounds[0], gt_mesh.bounds[0]) - origin
    hi = np.maximum(pred_mesh.bounds[1], gt_mesh.bounds[1]) - origin
    gx, gy = np.meshgrid(np.arange(lo[0] + cell_m / 2, hi[0], cell_m), np.arange(lo[1] + cell_m / 2, hi[1], cell_m))
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    z_from = float(hi[2]) + 1.0
    dz = _top_z(pred_scene, xy, z_from) - _top_z(gt_scene, xy, z_from)
    dz = dz[np.isfinite(dz)]
    count = max(200, int(pred_mesh.area * samples_per_m2))
    pts, _ = trimesh.sample.sample_surface(pred_mesh, count, seed=seed)
    dist = gt_scene.compute_distance(o3d.core.Tensor((pts - origin).astype(np.float32))).numpy()
    return {"height_rmse_m": float(np.sqrt(np.mean(dz ** 2))) if len(dz) else None,
            "surface_rmse_m": float(np.sqrt(np.mean(dist.astype(np.float64) ** 2))),
            "surface_p95_m": float(np.percentile(dist, 95))}


def _meshes(city_json) -> dict:
    """Building id -> trimesh of its solid, for the solids that can be triangulated (the others are left
    out: their geometry measures are None, and ``gsrecon validate`` says what is wrong with them)."""
    out = {}
    for b in read_cityjson(city_json):
        try:
            out[b.id] = solid_to_trimesh(b)
        except InputDataError:
            continue
    return out


def evaluate_buildings(pred_dir, gt_dir) -> dict:
    """``pred_dir`` as written by ``gsrecon buildings``; ``gt_dir`` a synth folder (or its ``gt/``)."""
    import shapely

    pred_dir, gt_dir = pathlib.Path(pred_dir), pathlib.Path(gt_dir)
    if (gt_dir / "gt").is_dir():
        gt_dir = gt_dir / "gt"
    fps = read_json(require_file(pred_dir / "footprints.geojson"))
    pred_fp = {f["properties"]["id"]: shapely.geometry.shape(f["geometry"]) for f in fps.get("features", [])
               if f.get("geometry") and f["properties"].get("model", f["properties"].get("status") == "ok")}
    gt_fp = gt_footprints(require_file(gt_dir / "buildings.city.json"))
    if not gt_fp:
        raise InputDataError(f"{gt_dir / 'buildings.city.json'}: no building footprints")
    fm = footprint_matches(pred_fp, gt_fp)
    pred_planes = read_json(require_file(pred_dir / "planes.json"))["planes"]
    gt_planes = read_json(require_file(gt_dir / "planes.json"))["planes"]
    pred_mesh = _meshes(require_file(pred_dir / "buildings.city.json"))
    gt_mesh = _meshes(gt_dir / "buildings.city.json")
    per_building = []
    for row in fm:
        gp = [p for p in gt_planes if p["building_id"] == row["gt"]]
        pp = [p for p in pred_planes if p["building_id"] == row["pred"]]
        geo = (geometry_metrics(pred_mesh[row["pred"]], gt_mesh[row["gt"]]) if row["pred"] in pred_mesh
               else {"height_rmse_m": None, "surface_rmse_m": None, "surface_p95_m": None})
        per_building.append({**row, **{k: v for k, v in plane_matches(pp, gp).items() if k != "thresholds"}, **geo})
    overall = plane_matches(pred_planes, gt_planes)

    def mean(key):
        v = [r[key] for r in per_building if r[key] is not None]
        return float(np.mean(v)) if v else None

    return {"buildings": per_building, "planes": overall,
            "mean_footprint_iou": float(np.mean([r["iou"] for r in fm])),
            "mean_plane_f1": float(np.mean([r["f1"] for r in per_building])),
            "mean_height_rmse_m": mean("height_rmse_m"), "mean_surface_rmse_m": mean("surface_rmse_m"),
            "mean_surface_p95_m": mean("surface_p95_m")}
