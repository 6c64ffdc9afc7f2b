"""The images -> dense cloud chain on a synthetic town, with per-stage times and the paper's
cloud metrics (Table 1 of the splatting paper) against the town's ground-truth surface.

    python tools/bench_fit.py --preset tiny --quality draft --work /tmp/bench_fit [--known-poses]
        [--ablation] [--export-ablation] [--json docs/bench/fit_tiny.json]
    python tools/bench_fit.py --preset demo --blocks 2 --config configs/demo.yaml --work W --export-ablation

Stages: synth (cached in WORK), sfm (pycolmap from the images, georeferenced by the town's ground
control points, else by the noisy GPS centres; or --known-poses), partition, fit, export, evaluate.
The cloud is evaluated as georeferenced, as the GPS centres alone would place the same model
(``gps_only``, when control points were used) and after a scaled ICP onto the reference (what
remains is the reconstruction's own error, without any georeferencing error).
``--ablation`` also fits with propagation off (same budget) and reports both, each scored by its depth
export and by its Gaussian-centre export (``source: centres``); ``--fit-seeds 0,1`` fits every variant
once per seed (same town, same SfM); ``--export-ablation`` also exports the fit at its training
resolution and with two agreeing views.

    python tools/bench_fit.py --preset demo --blocks 2 --config configs/demo.yaml --iterations 600 --work W --ablation \
        --fit-seeds 0,1 --json docs/bench/fit_demo_ablation.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import time

import numpy as np


def evaluate(pred_xyz, gt_xyz, thresholds=(0.2, 0.5)):
    from gsrecon.eval.cloud import cloud_metrics

    m = cloud_metrics(pred_xyz, gt_xyz, thresholds)
    return {"accuracy_mean_m": m.accuracy_mean_m, "accuracy_median_m": m.accuracy_median_m,
            "completeness_mean_m": m.completeness_mean_m, "completeness_median_m": m.completeness_median_m,
            **{f"precision_{t:g}": m.precision[t] for t in thresholds},
            **{f"recall_{t:g}": m.recall[t] for t in thresholds},
            **{f"fscore_{t:g}": m.fscore[t] for t in thresholds}, "n_pred": m.n_pred}


def aligned(pred_xyz, gt_xyz):
    """pred moved by a scaled ICP onto gt (identity start), and the similarity found."""
    from gsrecon.core.similarity import Similarity
    from gsrecon.fusion.register import RegisterConfig, icp

    cfg = RegisterConfig(icp_thresholds_m=(1.0, 0.5, 0.25), icp_method="point_to_point", voxel_m=0.25,
                         icp_max_iterations=300, icp_tolerance_m=1e-3)
    T, _, _ = icp(pred_xyz, gt_xyz, Similarity.identity(), cfg)
    moved = T.scale * pred_xyz @ T.R.T + T.t
    angle = float(np.degrees(np.arccos(np.clip((np.trace(T.R) - 1) / 2, -1, 1))))
    return moved, {"scale": T.scale, "rotation_deg": angle, "translation_m": [float(v) for v in T.t]}


def gps_placement(sfm_dir: pathlib.Path, cameras_json: pathlib.Path):
    """The similarity that would move this (control-point georeferenced) model to where its GPS camera
    centres alone put it: the GPS-only georeferencing of the same model, for comparison."""
    from gsrecon.core.similarity import solve_similarity
    from gsrecon.sfm.colmap import load_model

    rec, _ = load_model(sfm_dir)
    gps = {im["name"]: im["gps"] for im in json.loads(cameras_json.read_text())["images"]}
    pairs = [(im.projection_center(), gps[im.name]) for im in rec.images.values()
             if im.has_pose and im.name in gps]
    return solve_similarity(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])).transform


def run(args) -> dict:
    from gsrecon.core.io.clouds import read_ply
    from gsrecon.sfm import PartitionConfig, SfmConfig, partition, run_sfm
    from gsrecon.splat.config import ExportConfig, PropagationConfig, quality_config
    from gsrecon.splat.device import resolve_device
    from gsrecon.splat.export import export_dense
    from gsrecon.splat.fit import fit
    from gsrecon.synth import preset, synthesize

    work = pathlib.Path(args.work)
    times = {}
    town = work / f"town_{args.preset}_{args.seed}"
    if not (town / "scene.json").exists():
        t = time.perf_counter()
        synthesize(preset(args.preset, seed=args.seed), town)
        times["synth"] = time.perf_counter() - t
    sfm = work / ("sfm_known" if args.known_poses else "sfm")
    if args.reuse and (sfm / "sfm.json").exists() and (work / "part/blocks.json").exists():
        prev = json.loads((work / "bench.json").read_text()) if (work / "bench.json").exists() else {}
        times.update(prev.get("times_s", {}))
        info = json.loads((sfm / "sfm.json").read_text())
        registered, georef = f"{info['n_registered']}/{info['n_images']}", info["georef_rmse_m"]
        usable = sum(b["status"] == "ok" for b in json.loads((work / "part/blocks.json").read_text())["blocks"])
    else:
        t = time.perf_counter()
        res = run_sfm(town / "images", sfm, SfmConfig(known_poses=args.known_poses))
        times["sfm"] = time.perf_counter() - t
        registered, georef = f"{res.n_registered}/{res.n_images}", res.georef_rmse_m
        info = json.loads((sfm / "sfm.json").read_text())
        t = time.perf_counter()
        part = partition(sfm, work / "part", PartitionConfig(blocks_x=args.blocks, blocks_y=args.blocks))
        times["partition"] = time.perf_counter() - t
        usable = len(part.usable)
        (work / "bench.json").write_text(json.dumps({"times_s": times}))
    gt = read_ply(town / "gt/surface.ply").xyz
    variants = {"propagation": None}
    if args.ablation:
        variants["plain"] = PropagationConfig(interval=0)
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "threads": int(os.environ.get("GSRECON_NUM_THREADS", os.cpu_count() or 1)),
           "preset": args.preset, "seed": args.seed, "quality": args.quality, "config": args.config,
           "known_poses": args.known_poses,
           "registered": registered, "georef_rmse_m": georef,
           "georeferencing": {k: v for k, v in info.get("georeferencing", {}).items() if k != "transform"},
           "blocks": usable, "sparse": evaluate(read_ply(sfm / "points.ply").xyz, gt), "runs": {}}
    base = quality_config(args.quality, log_images_every=0)
    if args.config:                         # a run YAML's fit section (e.g. the demo's cut-down draft)
        from gsrecon.pipeline import load_run_config

        base = dataclasses.replace(load_run_config(args.config).fit, log_images_every=0)
    if args.device:
        base = dataclasses.replace(base, device=args.device)
    if args.iterations:
        base = dataclasses.replace(base, iterations=args.iterations)
    out["iterations"] = base.iterations
    out["device"] = str(resolve_device(base.device))
    export_cfg = ExportConfig(device=base.device)

    def export_scored(fit_dir, path, ecfg) -> dict:
        """Export ``fit_dir`` with ``ecfg``; time, points and the cloud metrics as georeferenced
        and after a scaled ICP onto the truth."""
        t = time.perf_counter()
        ex = export_dense(fit_dir, path, ecfg)
        seconds = time.perf_counter() - t
        pred = read_ply(path).xyz
        moved, T = aligned(pred, gt)
        row = {"export_s": seconds, "points": ex.n_points, "georeferenced": evaluate(pred, gt),
               "after_icp": evaluate(moved, gt), "icp": T}
        if gps is not None:
            row["gps_only"] = evaluate(gps.apply(pred), gt)
        return row

    gps = gps_placement(sfm, town / "cameras.json") if out["georeferencing"].get("method") == "gcp" else None

    seeds = [int(v) for v in args.fit_seeds.split(",")]
    for name, prop in variants.items():
        for seed in seeds:
            cfg = dataclasses.replace(base if prop is None else dataclasses.replace(base, propagation=prop),
                                      seed=seed)
            run_name = name if len(seeds) == 1 else f"{name}_seed{seed}"
            fit_dir = work / f"fit_{run_name}"
            if args.reuse and (fit_dir / "fit.json").exists():      # a finished fit: its own figures
                summary = json.loads((fit_dir / "fit.json").read_text())["summary"]
                t_fit = summary["seconds"]
            else:
                t = time.perf_counter()
                summary = fit(work / "part", fit_dir, cfg, resume=False).summary()
                t_fit = time.perf_counter() - t
            row = export_scored(fit_dir, work / f"dense_{run_name}.ply", export_cfg)
            out["runs"][run_name] = {"variant": name, "seed": seed, "fit_s": t_fit, "summary": summary, **row}
            if args.ablation:
                out["runs"][run_name]["centres"] = export_scored(
                    fit_dir, work / f"centres_{run_name}.ply", dataclasses.replace(export_cfg, source="centres"))
            if args.export_ablation and name == "propagation" and seed == seeds[0]:
                out["export_ablation"] = {
                    "trained resolution, 2 agreeing views":
                        export_scored(fit_dir, work / "dense_ablation.ply",
                                      dataclasses.replace(export_cfg, downscale=cfg.downscale, min_views=2)),
                    "twice the resolution, 2 agreeing views":
                        export_scored(fit_dir, work / "dense_ablation.ply", ExportConfig(min_views=2)),
                    "twice the resolution, 1 agreeing view (default)": row}
    out["times_s"] = {k: round(v, 1) for k, v in times.items()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quality", default="draft", choices=["draft", "default", "high"])
    p.add_argument("--blocks", type=int, default=1, help="blocks per axis")
    p.add_argument("--known-poses", action="store_true")
    p.add_argument("--ablation", action="store_true",
                   help="also fit without propagation; score every fit by its depth and its centre export")
    p.add_argument("--fit-seeds", default="0", help="fit every variant with each of these seeds (e.g. 0,1)")
    p.add_argument("--export-ablation", action="store_true",
                   help="also export at the training resolution and with 2 agreeing views")
    p.add_argument("--config", help="take the fit settings from this run YAML's fit section (e.g. configs/demo.yaml)")
    p.add_argument("--iterations", type=int, help="fit iterations (default: the config's or the quality's)")
    p.add_argument("--device", help="the fit's and the export's torch device (auto, cpu, cuda[:N]; default: the config's)")
    p.add_argument("--work", required=True)
    p.add_argument("--reuse", action="store_true", help="reuse the SfM, partition and finished fits in WORK")
    p.add_argument("--json")
    args = p.parse_args(argv)
    os.environ.setdefault("GSRECON_QUIET", "1")
    from gsrecon.core.runtime import configure_threads

    configure_threads()
    t0 = time.perf_counter()
    out = run(args)
    out["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out, indent=1))
    if args.json:
        from gsrecon.core.io.atomic import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
