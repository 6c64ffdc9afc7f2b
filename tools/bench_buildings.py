"""Building models on synthetic towns: roof-plane F1, footprint IoU, validity, roof height RMSE and
model-to-truth surface distance (issue #5's measures), on the simulated airborne lidar as generated and on a degraded copy (more range noise, a share of the
building points dropped).

    python tools/bench_buildings.py --seeds 71-76 --work /tmp/bench_buildings [--noise 0.10 --drop 0.3]
        [--method lod22|planes|lines|boxes] [--no-mask] [--classes] [--shift DX,DY] [--json docs/bench/buildings_tiny.json]
    python tools/bench_buildings.py --throughput 6,12 --method boxes,planes,lod22 [--json J]

Towns are generated in WORK (``gsrecon synth --preset PRESET --seed S``; cached). The degraded lidar is
simulated again with ``als_range_noise_m = NOISE`` (same town, same pulses) and then a random ``DROP``
share of its building-class points removed. Every run uses the town's orthophoto (the ``lines`` method
reads its roof lines from it), its true tree mask unless ``--no-mask``, the lidar's classes only with
``--classes``, and the default ``BuildingsConfig`` (one rule for every town). With ``--shift`` the ground filter
and the models work on the cloud and rasters moved by (DX, DY), and the models are scored moved back (a town
in a national grid's coordinates). Use seeds that were not used to develop the method.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import sys
import time

import numpy as np


def seeds_arg(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def town(preset: str, seed: int, work: pathlib.Path) -> pathlib.Path:
    from gsrecon.synth import preset as preset_cfg
    from gsrecon.synth import synthesize

    out = work / f"{preset}_s{seed}"
    if not (out / "scene.json").exists():
        synthesize(dataclasses.replace(preset_cfg(preset), seed=seed), out)
    return out


def degraded_lidar(preset: str, seed: int, noise: float, drop: float, out: pathlib.Path) -> pathlib.Path:
    from gsrecon.core.io.clouds import write_las
    from gsrecon.synth import preset as preset_cfg
    from gsrecon.synth.generate import synthesize_als

    if out.exists():
        return out
    cfg = dataclasses.replace(preset_cfg(preset), seed=seed, als_range_noise_m=noise)
    als = synthesize_als(cfg)
    building = np.asarray(als.fields["classification"]) == 6
    rng = np.random.default_rng([seed, 77])
    keep = ~(building & (rng.random(len(als)) < drop))
    write_las(out, als.subset(keep))
    return out


GEOMETRY = ("mean_height_rmse_m", "mean_surface_rmse_m", "mean_surface_p95_m")


def pooled_f1(buildings: list[dict]) -> dict:
    """Roof-plane precision, recall and F1 pooled over ``buildings`` (their predicted, correct, true and
    matched plane counts summed), rather than the mean of per-building F1."""
    pred = sum(b["predicted"] for b in buildings)
    correct = sum(b["correct"] for b in buildings)
    gt = sum(b["ground_truth"] for b in buildings)
    matched = sum(b["gt_matched"] for b in buildings)
    P = correct / pred if pred else 0.0
    R = matched / gt if gt else 0.0
    return {"precision": P, "recall": R, "f1": 2 * P * R / (P + R) if P + R else 0.0, "buildings": len(buildings)}


def by_kind(rows: list[dict], variant: str) -> dict:
    """Pooled F1 per roof type x footprint kind over every town's buildings: which type is worst."""
    kinds: dict = {}
    for r in rows:
        for b in r[variant]["buildings"]:
            kinds.setdefault(b["kind"], []).append(b)
    return {k: pooled_f1(v) for k, v in sorted(kinds.items())}


def moved_grid(grid, dx: float, dy: float):
    """``grid`` (a RasterGrid or None) moved by (dx, dy)."""
    return None if grid is None else dataclasses.replace(grid, x0=grid.x0 + dx, y0=grid.y0 + dy)


def move_records(res, dx: float, dy: float) -> None:
    """The solids and footprints of ``res`` (a BuildingsResult) moved by (dx, dy), in place."""
    import shapely

    for r in res.records:
        if r.solid is not None:
            r.solid.vertices = r.solid.vertices + np.array([dx, dy, 0.0])
        if r.footprint is not None:
            r.footprint = shapely.affinity.translate(r.footprint, dx, dy)


def run_one(cloud_path: pathlib.Path, town_dir: pathlib.Path, out: pathlib.Path, cfg, *, mask: bool = True,
            classes: bool = False, shift: tuple[float, float] = (0.0, 0.0)) -> dict:
    from gsrecon.core.io.clouds import read_cloud
    from gsrecon.core.io.rasters import read_raster
    from gsrecon.eval.buildings import evaluate_buildings
    from gsrecon.geom.buildings import reconstruct
    from gsrecon.geom.buildings_io import write_buildings
    from gsrecon.geom.ground import ground_filter

    cloud = read_cloud(cloud_path)
    tree_mask = grid = None
    if mask:
        mask_r = read_raster(town_dir / "ortho" / "trees.png", sidecar=town_dir / "ortho" / "ortho.json")
        tree_mask, grid = mask_r.array, mask_r.grid
    t = time.perf_counter()
    ortho_r = read_raster(town_dir / "ortho" / "ortho.tif")
    ortho, ortho_grid = ortho_r.array, ortho_r.grid
    xyz = cloud.xyz + np.array([shift[0], shift[1], 0.0])       # --shift: the town in a national grid's range
    res = reconstruct(xyz, ground_filter(xyz), cfg, tree_mask=tree_mask, mask_grid=moved_grid(grid, *shift),
                      ortho=ortho, ortho_grid=moved_grid(ortho_grid, *shift),
                      number_of_returns=cloud.fields.get("number_of_returns"),
                      classes=cloud.fields.get("classification") if classes else None)
    move_records(res, -shift[0], -shift[1])     # back to the town's frame, where its truth is
    seconds = time.perf_counter() - t          # the ground filter included
    rep = write_buildings(out, res, source=str(cloud_path), config=cfg)
    m = evaluate_buildings(out, town_dir)
    from gsrecon.core.io.cityjson import validate_cityjson

    file_problems = validate_cityjson(out / "buildings.city.json")   # the solids as written (1 mm coordinates)
    scene = json.loads((town_dir / "scene.json").read_text())
    kinds = {b["id"]: f"{b['roof_type']} {b['footprint']}" for b in scene["buildings"]}
    return {**{k: m[k] for k in GEOMETRY}, "mean_plane_f1": m["mean_plane_f1"],
            "mean_footprint_iou": m["mean_footprint_iou"],
            "valid": rep["valid"], "models": rep["models"], "candidates": rep["buildings"],
            "file_problems": file_problems,
            "lod22": sum(1 for r in res.models if r.solid.lod == "2.2"),
            "lod13": sum(1 for r in res.models if r.solid.lod == "1.3"), "seconds": round(seconds, 2),
            "buildings": [{**b, "kind": kinds.get(b["gt"], "")} for b in m["buildings"]]}


def throughput(lots: list[int], methods: list[str], seed: int = 201, workers: list[int] = (1,)) -> list[dict]:
    """Time of ``reconstruct`` (ground filter included) on ALS-only ``large`` towns of N x N lots, with the
    buildings modelled by each count of worker processes; peak RSS of this process (the workers' own is
    not in it)."""
    import resource

    from gsrecon.core.parallel import ParallelConfig
    from gsrecon.geom.buildings import BuildingsConfig, reconstruct
    from gsrecon.geom.ground import ground_filter
    from gsrecon.synth import preset as preset_cfg
    from gsrecon.synth.generate import synthesize_als

    rows = []
    for n in lots:
        als = synthesize_als(preset_cfg("large", seed=seed, lots_x=n, lots_y=n, park_lots=max(1, n * n // 12)))
        for method, w in [(m, w) for m in methods for w in workers]:
            t = time.perf_counter()
            ground = ground_filter(als.xyz)
            ground_s = time.perf_counter() - t
            res = reconstruct(als.xyz, ground, BuildingsConfig(method=method, parallel=ParallelConfig(workers=w)))
            seconds = time.perf_counter() - t
            res.seconds = {"ground": ground_s, **res.seconds}
            models = res.models
            row = {"lots": f"{n}x{n}", "points": len(als), "method": method, "workers": w,
                   "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024), "candidates": len(res.records),
                   "models": len(models), "valid": sum(1 for r in models if not r.problems),
                   "seconds": round(seconds, 2), "stages_s": {k: round(v, 2) for k, v in res.seconds.items()},
                   "buildings_per_s": round(len(models) / res.seconds["models"], 2) if res.seconds["models"] else None}
            rows.append(row)
            print(f"{row['lots']} lots, {row['points']:,} points, {method}, {w} worker(s): {row['models']} models "
                  f"({row['valid']} valid) of {row['candidates']} candidates in {seconds:.1f} s "
                  f"(ground {res.seconds['ground']:.1f}, candidates {res.seconds['candidates']:.1f}, "
                  f"models {res.seconds['models']:.1f} s: {row['buildings_per_s']} buildings/s)", flush=True)
    return rows


def pool_runs(paths: list[pathlib.Path]) -> int:
    """Pooled roof-plane F1 of each condition over every building of earlier runs (their ``--json``)."""
    rows = []
    for p in paths:
        if not p.is_file():
            sys.exit(f"{p}: no such file")
        rows += json.loads(p.read_text())["rows"]
    for v in ("clean", "degraded"):
        s = pooled_f1([b for r in rows for b in r[v]["buildings"]])
        print(f"{v}: pooled F1 {s['f1']:.4f} (precision {s['precision']:.3f}, recall {s['recall']:.3f}) over "
              f"{s['buildings']} buildings of {len(rows)} towns")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=seeds_arg, help="e.g. 71-76 or 71,73")
    ap.add_argument("--throughput", help="instead: time on ALS-only 'large' towns of N x N lots, e.g. 6,12 "
                                         "(--method may list several, comma-separated)")
    ap.add_argument("--workers", default="1", help="with --throughput: worker process counts, e.g. 1,2")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--work", type=pathlib.Path, default=pathlib.Path("bench_buildings_work"))
    ap.add_argument("--noise", type=float, default=0.10, help="range noise of the degraded lidar (m)")
    ap.add_argument("--drop", type=float, default=0.3, help="share of building points dropped")
    ap.add_argument("--method", default="lod22")
    ap.add_argument("--no-mask", action="store_true", help="withhold the true tree mask (the point rule alone)")
    ap.add_argument("--classes", action="store_true", help="give the lidar's ASPRS classes (default: stripped)")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE", help="BuildingsConfig override (repeatable)")
    ap.add_argument("--shift", default="0,0", metavar="DX,DY",
                    help="model every town moved by this many metres (e.g. 2600000,1200000: LV95's range), scored "
                         "moved back")
    ap.add_argument("--json", type=pathlib.Path)
    ap.add_argument("--pool", type=pathlib.Path, nargs="+", metavar="JSON",
                    help="instead: pooled F1 over the towns of earlier runs' --json files (each condition)")
    args = ap.parse_args(argv)
    if args.pool:
        return pool_runs(args.pool)
    if args.throughput:
        rows = throughput([int(x) for x in args.throughput.split(",")], args.method.split(","),
                          workers=[int(x) for x in args.workers.split(",")])
        if args.json:
            from gsrecon.core.io import write_json

            write_json(args.json, {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                               "threads": os.environ.get("GSRECON_NUM_THREADS")}, "rows": rows})
        return 0
    if not args.seeds:
        ap.error("--seeds is required (or --throughput)")
    args.work.mkdir(parents=True, exist_ok=True)
    from gsrecon.core.config import from_dict, parse_overrides
    from gsrecon.geom.buildings import BuildingsConfig

    cfg = from_dict(BuildingsConfig, {"method": args.method, **parse_overrides(args.set)}, source="command line")
    rows = []
    for seed in args.seeds:
        td = town(args.preset, seed, args.work)
        kw = {"mask": not args.no_mask, "classes": args.classes,
              "shift": tuple(float(v) for v in args.shift.split(","))}
        tag = f"{args.method}{'_nomask' if args.no_mask else ''}{'_classes' if args.classes else ''}"
        clean = run_one(td / "lidar" / "als.las", td, args.work / f"out_s{seed}_{tag}_clean", cfg, **kw)
        deg_path = degraded_lidar(args.preset, seed, args.noise, args.drop,
                                  args.work / f"{args.preset}_s{seed}_n{args.noise:g}_d{args.drop:g}.las")
        degraded = run_one(deg_path, td, args.work / f"out_s{seed}_{tag}_degraded", cfg, **kw)
        rows.append({"seed": seed, "clean": clean, "degraded": degraded})
        print(f"seed {seed}: F1 {clean['mean_plane_f1']:.3f} (degraded {degraded['mean_plane_f1']:.3f}), "
              f"footprint IoU {clean['mean_footprint_iou']:.3f} ({degraded['mean_footprint_iou']:.3f}), "
              f"valid {clean['valid']}/{clean['models']} ({degraded['valid']}/{degraded['models']}), "
              f"LoD2.2 {clean['lod22']} ({degraded['lod22']}), LoD1.3 {clean['lod13']} ({degraded['lod13']}), "
              f"height RMSE {clean['mean_height_rmse_m']:.3f} m ({degraded['mean_height_rmse_m']:.3f}), "
              f"{clean['seconds']:.1f} s", flush=True)
    summary = {v: {"mean_plane_f1": float(np.mean([r[v]["mean_plane_f1"] for r in rows])),
                   "mean_footprint_iou": float(np.mean([r[v]["mean_footprint_iou"] for r in rows])),
                   **{k: float(np.mean([r[v][k] for r in rows])) for k in GEOMETRY},
                   "valid": sum(r[v]["valid"] for r in rows), "models": sum(r[v]["models"] for r in rows),
                   "file_problems": sum(len(r[v]["file_problems"]) for r in rows),
                   "buildings_gt": sum(len(r[v]["buildings"]) for r in rows),
                   "pooled": pooled_f1([b for r in rows for b in r[v]["buildings"]]),
                   "by_kind": by_kind(rows, v)} for v in ("clean", "degraded")}
    for v, s in summary.items():
        print(f"{v}: mean roof-plane F1 {s['mean_plane_f1']:.3f}, footprint IoU {s['mean_footprint_iou']:.3f}, "
              f"roof height RMSE {s['mean_height_rmse_m']:.3f} m, surface distance RMSE {s['mean_surface_rmse_m']:.3f} m "
              f"(p95 {s['mean_surface_p95_m']:.3f} m), "
              f"{s['valid']}/{s['models']} valid solids for {s['buildings_gt']} true buildings, "
              f"{s['file_problems']} problem(s) in the written CityJSON; pooled F1 {s['pooled']['f1']:.3f}")
    print("roof type x footprint: pooled F1 clean (degraded), buildings")
    for kind, k in summary["clean"]["by_kind"].items():
        print(f"  {kind:24s} {k['f1']:.3f} ({summary['degraded']['by_kind'].get(kind, {}).get('f1', float('nan')):.3f})"
              f", {k['buildings']}")
    if args.json:
        from gsrecon.core.io import write_json

        write_json(args.json, {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                           "threads": os.environ.get("GSRECON_NUM_THREADS")},
                               "args": {"seeds": args.seeds, "preset": args.preset, "noise": args.noise,
                                        "drop": args.drop, "method": args.method, "set": args.set or [],
                                        "tree_mask": not args.no_mask, "classes": args.classes},
                               "summary": summary, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
