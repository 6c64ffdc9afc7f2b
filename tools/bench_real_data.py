"""Real data in, real data out: the figures of docs/real-data.md.

    python tools/bench_real_data.py brighton [--data ../shared/data] [--run runs/brighton]
                                             [--json docs/bench/real_brighton.json]
    python tools/bench_real_data.py lens     [--data ../shared/data] [--run runs/lens] [--json docs/bench/real_lens.json]
    python tools/bench_real_data.py swiss    [--data ../shared/data] [--run runs/swiss] [--json docs/bench/real_swiss.json]

``brighton``: ``gsrecon run --images brighton_uav/images --config configs/brighton.yaml`` (a draft fit on the
CPU), then our dense cloud against OpenDroneMap's ``model.laz`` of the same photos and GPS: as georeferenced
(median distance: placement), and after a similarity ICP of ours onto theirs (median distance, and the share
of their points within 0.25 m of ours: shape and completeness). Also per step time, images registered, the
georeferencing and the CRS of every output.

``lens``: SfM of the Brighton photos with a pinhole, a one-term radial and the default (OPENCV) camera: the
reprojection error of each, and its sparse points against OpenDroneMap's cloud after a rigid ICP (the height
difference by distance from the site's centre: a lens left out of the model bends the surface).

``swiss``: every GeoTIFF under ``detectree_swiss/`` read; the orthophotos through ``gsrecon segment``
unconverted, and the lidar through ``gsrecon ground``; the CRS of every output.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gsrecon.core.crs import crs_label, parse_crs, read_sidecar  # noqa: E402
from gsrecon.core.errors import InputDataError  # noqa: E402
from gsrecon.core.io.clouds import read_cloud, read_las  # noqa: E402
from gsrecon.core.io.rasters import describe, geotiff_info, read_image  # noqa: E402
from gsrecon.core.runtime import num_threads  # noqa: E402

GSRECON = [sys.executable, "-m", "gsrecon"]


def machine() -> dict:
    return {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "threads": num_threads(),
            "python": platform.python_version()}


def _gsrecon(*args) -> float:
    t0 = time.perf_counter()
    subprocess.run([*GSRECON, *map(str, args)], check=True, cwd=ROOT)
    return time.perf_counter() - t0


def output_crs(run: pathlib.Path) -> dict:
    """The CRS each output of a run carries, read back from the file itself."""
    out = {}
    for path in sorted(run.rglob("*")):
        rel = str(path.relative_to(run))
        if "/BLOCK" in rel or "block_" in rel or rel.startswith(("fit/", "partition/")) or path.is_dir():
            continue
        suffix = path.suffix.lower()
        try:
            if suffix in (".tif", ".tiff"):
                out[rel] = crs_label(geotiff_info(path).crs)
            elif suffix in (".las", ".laz"):
                out[rel] = crs_label(read_las(path).crs)
            elif suffix in (".ply", ".obj", ".stl"):
                out[rel] = crs_label(read_sidecar(path))
            elif path.name.endswith(".city.json"):
                out[rel] = json.loads(path.read_text()).get("metadata", {}).get("referenceSystem") or "none"
            elif path.name == "sfm.json":
                out[rel] = crs_label(parse_crs(json.loads(path.read_text()).get("crs")))
        except InputDataError as e:
            out[rel] = f"unreadable: {e}"
    return out


def compare_clouds(ours_path: pathlib.Path, theirs_path: pathlib.Path, within_m: float = 0.25, seed: int = 0,
                   sample: int = 100_000, with_scale: bool = True) -> dict:
    """Ours against theirs as placed, then after a similarity ICP of ours onto theirs. Distances as placed are
    those of ``sample`` of our points to every 5th of theirs (metres apart, a nearest-neighbour search of the
    whole clouds takes hours); after the ICP, all of ours and all of theirs."""
    from scipy.spatial import cKDTree

    from gsrecon.core.similarity import Similarity
    from gsrecon.fusion.register import RegisterConfig, icp

    ours, theirs = read_cloud(ours_path), read_cloud(theirs_path)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(ours), min(sample, len(ours)), replace=False)
    coarse_target = theirs.xyz[::5]
    d0, nearest = cKDTree(coarse_target).query(ours.xyz[pick], workers=-1)
    # the ICP starts from the median offset to the nearest of their points (a translation), then refines
    shift = np.median(coarse_target[nearest] - ours.xyz[pick], axis=0)
    cfg = RegisterConfig(voxel_m=0.25, icp_thresholds_m=(3.0, 1.0, 0.5), icp_max_iterations=300,
                         expected_overlap=0.3, icp_max_points=sample, icp_with_scale=with_scale)
    T, m, iterations = icp(ours.xyz[pick], coarse_target, Similarity(1.0, np.eye(3), shift), cfg, rng=rng)
    moved = T.apply(ours.xyz)
    d1 = cKDTree(theirs.xyz).query(moved, workers=-1)[0]
    back = cKDTree(moved).query(theirs.xyz, workers=-1)[0]
    return {"ours_points": len(ours), "theirs_points": len(theirs), "ours_crs": crs_label(ours.crs),
            "theirs_crs": crs_label(theirs.crs),
            "as_placed": {"median_m": float(np.median(d0)), "p90_m": float(np.percentile(d0, 90)),
                          "median_offset_m": shift.tolist(), "sampled": len(pick), "of_theirs": len(coarse_target)},
            "icp": {"scale": T.scale, "translation_m": T.t.tolist(), "angles_deg": list(T.angles_deg()),
                    "iterations": iterations, "median_m": float(np.median(d1)),
                    "p90_m": float(np.percentile(d1, 90)),
                    f"theirs_within_{within_m}_m": float((back <= within_m).mean()),
                    f"ours_within_{within_m}_m": float((d1 <= within_m).mean())}}


def flying_height(sfm_dir: pathlib.Path, images: pathlib.Path) -> dict:
    """The cameras' median height above the median sparse point (on Brighton: the beach) against DJI's
    relative altitude (above the take-off point): a stretched or squashed model shows here."""
    from gsrecon.core.io.photos import read_photo
    from gsrecon.sfm.colmap import load_model

    rec, _ = load_model(sfm_dir)
    cams = np.median([im.projection_center()[2] for im in rec.images.values() if im.has_pose])
    ground = np.median(read_cloud(sfm_dir / "points.ply").xyz[:, 2])
    rel = [read_photo(p).rel_alt_m for p in sorted(images.iterdir()) if p.suffix.lower() in (".jpg", ".jpeg")]
    rel = [r for r in rel if r is not None]
    return {"cameras_above_sparse_median_m": float(cams - ground),
            "dji_relative_altitude_median_m": float(np.median(rel)) if rel else None}


def brighton(data: pathlib.Path, run: pathlib.Path) -> dict:
    images = data / "brighton_uav" / "images"
    rc = subprocess.run([*GSRECON, "run", "--images", images, "--config", "configs/brighton.yaml", "--out", run],
                        cwd=ROOT).returncode
    steps = {}
    for manifest in sorted(run.glob("*/manifest.json")):
        m = json.loads(manifest.read_text())
        steps[manifest.parent.name] = {"seconds": m["timings_s"].get("total"), "summary": m.get("summary", {})}
    sfm = json.loads((run / "sfm" / "sfm.json").read_text())
    geo = sfm["georeferencing"]
    res = {"run_exit_code": rc, "steps_s": {k: v["seconds"] for k, v in steps.items()},
           "sfm": {"registered": sfm["n_registered"], "images": sfm["n_images"], "points": sfm["n_points"],
                   "method": geo.get("method"), "centres_from": geo.get("centres_from"), "crs": geo.get("crs"),
                   "rmse_m": geo.get("rmse_m"), "camera_residual_median_m": geo.get("camera_residual_median_m"),
                   "intrinsics": sfm.get("intrinsics")},
           "fit": steps.get("fit", {}).get("summary", {}).get("scene_test"),
           "failed": {k: v["summary"].get("failed") for k, v in steps.items() if v["summary"].get("failed")},
           "output_crs": output_crs(run)}
    res["heights"] = flying_height(run / "sfm", images)
    dense = run / "export" / "dense.ply"
    if dense.is_file():
        res["vs_odm"] = {"similarity": compare_clouds(dense, data / "brighton_uav" / "model.laz"),
                         "rigid": compare_clouds(dense, data / "brighton_uav" / "model.laz", with_scale=False)}
    return res


def sparse_against(sparse_xyz: np.ndarray, theirs_xyz: np.ndarray, bands=(0, 15, 30, 45, 80)) -> dict:
    """Sparse points against a reference cloud: a rigid point-to-point ICP (from the median offset), then each
    point's height above the median of the 8 nearest reference points in xy (within 0.3 m), as a whole and
    by distance from the points' centre (``bands``, metres)."""
    from scipy.spatial import cKDTree

    from gsrecon.core.similarity import Similarity
    from gsrecon.fusion.register import RegisterConfig, icp

    _, j = cKDTree(theirs_xyz[::5]).query(sparse_xyz, workers=-1)
    shift = np.median(theirs_xyz[::5][j] - sparse_xyz, axis=0)
    cfg = RegisterConfig(voxel_m=0.25, icp_thresholds_m=(1.5, 0.5), icp_max_iterations=1000, expected_overlap=0.3,
                         icp_with_scale=False, icp_method="point_to_point")
    T, _, _ = icp(sparse_xyz, theirs_xyz, Similarity(1.0, np.eye(3), shift), cfg)
    p = T.apply(sparse_xyz)
    d, j = cKDTree(theirs_xyz[:, :2]).query(p[:, :2], k=8, distance_upper_bound=0.3, workers=-1)
    ok = np.isfinite(d).all(axis=1)
    dz = p[ok, 2] - np.median(theirs_xyz[j[ok], 2], axis=1)
    r = np.linalg.norm(p[ok, :2] - p[ok, :2].mean(axis=0), axis=1)
    return {"points_compared": int(ok.sum()), "abs_dz_median_m": float(np.median(np.abs(dz))),
            "within_0.25_m": float((np.abs(dz) <= 0.25).mean()), "icp_angles_deg": list(T.angles_deg()),
            "dz_median_by_radius_m": {f"{a}-{b}": float(np.median(dz[(r >= a) & (r < b)]))
                                      for a, b in zip(bands, bands[1:]) if ((r >= a) & (r < b)).any()}}


def lens(data: pathlib.Path, run: pathlib.Path) -> dict:
    import pycolmap

    from gsrecon.sfm import SfmConfig, run_sfm

    theirs = read_cloud(data / "brighton_uav" / "model.laz").xyz
    out = {}
    for model in ("PINHOLE", "SIMPLE_RADIAL", "auto"):
        folder = run / model.lower()
        res = run_sfm(data / "brighton_uav" / "images", folder, SfmConfig(camera_model=model))
        taken = folder / ("sparse_distorted" if (folder / "sparse_distorted").is_dir() else "sparse")
        rec = pycolmap.Reconstruction(str(taken))
        cam = next(iter(rec.cameras.values()))
        out[model] = {"camera": cam.model.name, "params": [round(float(v), 6) for v in cam.params],
                      "reprojection_px_mean": float(np.mean([p.error for p in rec.points3D.values()])),
                      "registered": res.n_registered, "georef_rmse_m": res.georef_rmse_m,
                      "vs_odm": sparse_against(read_cloud(folder / "points.ply").xyz, theirs)}
    return out


def swiss(data: pathlib.Path, out: pathlib.Path) -> dict:
    root = data / "detectree_swiss"
    tiffs = sorted(root.rglob("*.tif"))
    rows = []
    for p in tiffs:
        rel = str(p.relative_to(root))
        row = {"file": rel}
        try:
            info = geotiff_info(p)
            row.update(read="georeferenced", describe=describe(info))
        except InputDataError as e:         # the label masks: pixels only
            read_image(p)
            row.update(read="pixels only", why=str(e).split(": ", 1)[-1])
        if row["read"] == "georeferenced" and info.count >= 3:
            mask = out / "segment" / rel
            row["segment_s"] = round(_gsrecon("segment", p, "--model", "models/treeseg-synth.onnx", "--out", mask,
                                              "-q"), 2)
            row["mask_crs"] = crs_label(geotiff_info(mask).crs)
        rows.append(row)
    lidar = root / "lidar" / "lidar.laz"
    ground_s = _gsrecon("ground", lidar, "--out", out / "ground", "-q")
    src, derived = read_las(lidar), read_las(out / "ground" / "ground.las")
    same = all(src.las.points.array[n].tobytes() == derived.las.points.array[n].tobytes()
               for n in src.las.points.array.dtype.names if n not in ("classification", "raw_classification"))
    return {"tiffs": len(tiffs), "read": sum(1 for r in rows if r["read"]),
            "segmented": sum("mask_crs" in r for r in rows),
            "masks_in_input_crs": all(r["mask_crs"] == crs_label(geotiff_info(root / r["file"]).crs)
                                      for r in rows if "mask_crs" in r),
            "rows": rows,
            "lidar": {"points": len(src), "crs": crs_label(src.crs), "ground_s": round(ground_s, 1),
                      "ground_las_crs": crs_label(derived.crs),
                      "dtm_crs": crs_label(geotiff_info(out / "ground" / "dtm.tif").crs),
                      "records_kept_but_class": same,
                      "vlrs_kept": [v.record_id for v in derived.las.header.vlrs] ==
                                   [v.record_id for v in src.las.header.vlrs]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["brighton", "lens", "swiss"])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--run", default=None, help="run folder (default runs/brighton or runs/swiss)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    data = pathlib.Path(args.data)
    run = pathlib.Path(args.run or ROOT / "runs" / args.what).resolve()
    t0 = time.perf_counter()
    res = {"brighton": brighton, "lens": lens, "swiss": swiss}[args.what](data, run)
    res = {"what": args.what, **machine(), "wall_s": round(time.perf_counter() - t0, 1), **res}
    text = json.dumps(res, indent=1)
    print(text)
    if args.json:
        pathlib.Path(args.json).write_text(text + "\n")


if __name__ == "__main__":
    main()
