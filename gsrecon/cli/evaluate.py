"""``gsrecon evaluate cloud|mask|buildings|ground``: metrics against a reference."""

from __future__ import annotations

import pathlib

from gsrecon.cli.commands import help_of
from gsrecon.cli.common import add_common, command, table
from gsrecon.core.crs import common_crs, require_metric
from gsrecon.core.errors import InputDataError
from gsrecon.core.io import write_json
from gsrecon.core.io.clouds import read_cloud
from gsrecon.core.io.rasters import read_image
from gsrecon.eval.buildings import evaluate_buildings
from gsrecon.eval.cloud import cloud_metrics
from gsrecon.eval.ground import surface_ground_errors
from gsrecon.eval.masks import mask_metrics


def cmd_evaluate_mask(args) -> int:
    m = mask_metrics(read_image(args.pred, grayscale=True), read_image(args.gt, grayscale=True))
    print(table([{k: v for k, v in m.items()}], list(m)))
    if args.out:
        write_json(args.out, {"pred": str(args.pred), "gt": str(args.gt), **m})
    return 0


def cmd_evaluate(args) -> int:
    gt = pathlib.Path(args.gt)
    if gt.is_dir():
        gt = gt / "gt" / "surface.ply" if (gt / "gt").is_dir() else gt / "surface.ply"
    thresholds = tuple(float(t) for t in args.thresholds.split(","))
    pred, ref = read_cloud(args.pred), read_cloud(gt)
    require_metric(pred.crs, str(args.pred), "scoring at thresholds in metres")
    common_crs({str(args.pred): pred.crs, str(gt): ref.crs})
    m = cloud_metrics(pred.xyz, ref.xyz, thresholds)
    rows = [{"threshold_m": t, "precision": m.precision[t], "recall": m.recall[t], "fscore": m.fscore[t]}
            for t in thresholds]
    print(f"accuracy mean {m.accuracy_mean_m:.4f} m (median {m.accuracy_median_m:.4f}), completeness mean "
          f"{m.completeness_mean_m:.4f} m (median {m.completeness_median_m:.4f}); {m.n_pred} predicted, "
          f"{m.n_ref} reference points ({gt}); {m.n_outside} predicted points outside the reference area left out")
    print(table(rows, ["threshold_m", "precision", "recall", "fscore"]))
    if args.out:
        write_json(args.out, {"pred": str(args.pred), "gt": str(gt), **m.to_json()})
    return 0


def cmd_evaluate_buildings(args) -> int:
    m = evaluate_buildings(args.pred, args.gt)
    print(table(m["buildings"], ["gt", "pred", "iou", "predicted", "ground_truth", "correct", "precision",
                                  "recall", "f1", "height_rmse_m", "surface_rmse_m", "surface_p95_m"]))
    pl = m["planes"]
    print(f"roof planes: precision {pl['precision']:.3f}, recall {pl['recall']:.3f}, F1 {pl['f1']:.3f} "
          f"(angle <= {pl['thresholds']['angle_deg']} deg, offset <= {pl['thresholds']['offset_m']} m, "
          f"IoU >= {pl['thresholds']['iou']}); mean footprint IoU {m['mean_footprint_iou']:.3f}")
    if m["mean_surface_rmse_m"] is not None:
        print(f"geometry (mean per building): roof height RMSE {m['mean_height_rmse_m']:.3f} m, model-to-truth "
              f"surface distance RMSE {m['mean_surface_rmse_m']:.3f} m, 95th percentile {m['mean_surface_p95_m']:.3f} m")
    if args.out:
        write_json(args.out, m)
    return 0


def cmd_evaluate_ground(args) -> int:
    pred = pathlib.Path(args.pred)
    pred = pred / "ground.las" if pred.is_dir() else pred
    gt = pathlib.Path(args.gt)
    if gt.is_dir():
        gt = gt / "gt" / "surface_all.ply" if (gt / "gt").is_dir() else gt / "surface_all.ply"
    cloud, ref = read_cloud(pred), read_cloud(gt)
    common_crs({str(pred): cloud.crs, str(gt): ref.crs})
    if "classification" not in cloud.fields:
        raise InputDataError(f"{pred}: no ASPRS classes (2 = ground): give the ground.las of gsrecon ground")
    if "semantic" not in ref.fields:
        raise InputDataError(f"{gt}: no 'semantic' field: give a synth folder (its gt/surface_all.ply)")
    e = surface_ground_errors(cloud.xyz, cloud.fields["classification"] == 2, ref.xyz, ref.fields["semantic"],
                              args.max_distance)
    print(table([e], ["kappa", "total", "type1", "type2", "building_as_ground", "roof_as_ground", "wall_as_ground",
                      "shrub_as_ground", "labelled", "points"]))
    if args.out:
        write_json(args.out, {"pred": str(pred), "gt": str(gt), **e})
    return 0


def register(sub) -> None:
    ev = sub.add_parser("evaluate", help=help_of("evaluate"))
    evs = ev.add_subparsers(dest="what", required=True)
    ec = evs.add_parser("cloud", help="accuracy, completeness, precision/recall/F-score of a cloud")
    ec.add_argument("--pred", required=True)
    ec.add_argument("--gt", required=True, help="reference cloud, or a synth folder (uses gt/surface.ply)")
    ec.add_argument("--thresholds", default="0.2,0.5")
    ec.add_argument("--out", help="write the metrics as JSON")
    add_common(ec)
    ec.set_defaults(func=cmd_evaluate)
    em = command(evs, "mask", cmd_evaluate_mask, "Dice, IoU, accuracy of a binary mask against a reference mask",
                 config=False)
    em.add_argument("--pred", required=True)
    em.add_argument("--gt", required=True)
    em.add_argument("--out", help="write the metrics as JSON")
    eb = command(evs, "buildings", cmd_evaluate_buildings, "footprint IoU and roof-plane precision/recall/F1",
                 config=False)
    eb.add_argument("--pred", required=True, help="folder written by gsrecon buildings")
    eb.add_argument("--gt", required=True, help="synth folder (or its gt/)")
    eb.add_argument("--out", help="write the metrics as JSON")
    eg = command(evs, "ground", cmd_evaluate_ground, "ground-filter errors of a cloud without classes against the "
                 "synthetic town's labelled surfaces", config=False)
    eg.add_argument("--pred", required=True, help="ground.las written by gsrecon ground (or its folder)")
    eg.add_argument("--gt", required=True, help="synth folder (uses gt/surface_all.ply) or a labelled PLY")
    eg.add_argument("--max-distance", type=float, default=0.5,
                    help="points farther than this from every truth sample are left out (m)")
    eg.add_argument("--out", help="write the metrics as JSON")
