"""The figures of a run's steps against the synthetic town's truth: each ``score_STEP(ctx, folder, report)``
writes the step's ``metrics.json`` and returns the numbers its manifest keeps (``ctx``: the run's
:class:`~gsrecon.pipeline.run.RunContext`); :func:`score_text` is their line in the run table."""

from __future__ import annotations

import pathlib

import numpy as np

from gsrecon.core.io import write_json
from gsrecon.core.io.clouds import read_las, read_ply
from gsrecon.core.io.rasters import read_geotiff, read_raster
from gsrecon.eval.buildings import evaluate_buildings
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.eval.ground import filter_errors, surface_ground_errors
from gsrecon.eval.masks import mask_metrics_on_grid
from gsrecon.geom.ground import GroundResult
from gsrecon.pipeline.stage import StageReport


def score_export(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    m = cloud_metrics(read_ply(folder / "dense.ply").xyz, read_ply(ctx.synth / "gt" / "surface.ply").xyz,
                      (0.2, 0.5))
    write_json(folder / "metrics.json", {"reference": "synth/gt/surface.ply", **m.to_json(),
                                         "ortho_coverage": report.summary["ortho_coverage"]})
    return {"accuracy_m": m.accuracy_mean_m, "completeness_m": m.completeness_mean_m, "fscore_0.5": m.fscore[0.5],
            "fscore_0.2": m.fscore[0.2]}


def score_segment(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    ortho, rendered = ctx.segment_ortho()
    pred_r = read_geotiff(folder / "trees.tif")
    pred, grid = pred_r.array, pred_r.grid
    gt_r = read_raster(ctx.synth / "ortho" / "trees.png", sidecar=ctx.synth / "ortho" / "ortho.json")
    gt, gt_grid = gt_r.array, gt_r.grid
    gt = gt[..., 0] if gt.ndim == 3 else gt
    # a rendered orthophoto is scored where the fitted scene covers it (its DSM is finite there)
    valid = np.isfinite(read_geotiff(ortho.parent / "dsm.tif").array) if rendered else None
    m = mask_metrics_on_grid(pred, grid, gt, gt_grid, valid)
    write_json(folder / "metrics.json", {"ortho": str(ortho), "rendered": rendered, "model": ctx.cfg.segment_model,
                                         **m})
    return {"dice": m["dice"], "accuracy": m["accuracy"], "rendered_ortho": rendered, "scored_share": m["scored_share"]}


def score_ground(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    als = read_las(ctx.synth / "lidar" / "als.las")
    res = report.result if isinstance(report.result, GroundResult) else None
    ground = res.ground if res is not None else read_las(folder / "ground.las").fields["classification"] == 2
    e = filter_errors(ground, als.fields["classification"] == 2)
    write_json(folder / "metrics.json", e)
    return {"total_error": e["total"], "type1": e["type1"], "type2": e["type2"], "kappa": e["kappa"]}


def score_uav_ground(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    """The images-only dense cloud's ground against the town's labelled surface (``gt/surface_all.ply``)."""
    cloud = read_ply(ctx.dir("export") / "dense.ply")
    res = report.result if isinstance(report.result, GroundResult) else None
    ground = res.ground if res is not None else read_las(folder / "ground.las").fields["classification"] == 2
    truth = read_ply(ctx.synth / "gt" / "surface_all.ply")
    e = surface_ground_errors(cloud.xyz, ground, truth.xyz, truth.fields["semantic"])
    write_json(folder / "metrics.json", {"reference": "synth/gt/surface_all.ply (nearest sample's class)", **e})
    return {"total_error": e["total"], "type1": e["type1"], "type2": e["type2"], "kappa": e["kappa"],
            "building_as_ground": e["building_as_ground"], "labelled": e["labelled"],
            "shrub_as_ground": e["shrub_as_ground"] if e["shrub_points"] else None}


def score_buildings(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    m = evaluate_buildings(folder, ctx.synth)
    write_json(folder / "metrics.json", m)
    return {"gt_buildings": len(m["buildings"]), "footprint_iou": m["mean_footprint_iou"], "plane_f1": m["planes"]["f1"]}


def score_fusion(ctx, folder: pathlib.Path, report: StageReport) -> dict:
    m = cloud_metrics(read_ply(folder / "fused.ply").xyz, read_ply(ctx.synth / "gt" / "surface.ply").xyz, (0.2, 0.5))
    write_json(folder / "metrics.json", {"reference": "synth/gt/surface.ply", **m.to_json()})
    return {"accuracy_m": m.accuracy_mean_m, "completeness_m": m.completeness_mean_m, "fscore_0.5": m.fscore[0.5],
            "fscore_0.2": m.fscore[0.2]}


def score_text(s: dict) -> str:
    if "accuracy_m" in s:
        return (f"accuracy {s['accuracy_m']:.3f} m, completeness {s['completeness_m']:.3f} m, F(0.5 m) "
                f"{s['fscore_0.5']:.3f}, F(0.2 m) {s['fscore_0.2']:.3f}")
    if "dice" in s:
        src = "rendered from the fitted scene" if s.get("rendered_ortho") else "true orthophoto"
        return f"({src}) Dice {s['dice']:.3f}, accuracy {s['accuracy']:.4f} against the true mask"
    if "building_as_ground" in s:
        return (f"kappa {s['kappa']:.3f}, total error {100 * s['total_error']:.2f} % (type I "
                f"{100 * s['type1']:.2f} %, type II {100 * s['type2']:.2f} %), building points as ground "
                f"{100 * s['building_as_ground']:.2f} %"
                + (f", shrub and hedge points {100 * s['shrub_as_ground']:.1f} %" if s.get("shrub_as_ground") is not None
                   else "")
                + f" against the town's surfaces ({100 * s['labelled']:.0f} % of the points within 0.5 m of them)")
    if "total_error" in s:
        return (f"total error {100 * s['total_error']:.2f} % (type I {100 * s['type1']:.2f} %, type II "
                f"{100 * s['type2']:.2f} %) against its classes")
    if "plane_f1" in s:
        return (f"{s['gt_buildings']} true buildings, footprint IoU {s['footprint_iou']:.3f}, "
                f"roof-plane F1 {s['plane_f1']:.2f}")
    return ""
