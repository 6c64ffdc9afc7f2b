#!/usr/bin/env python
"""Tree segmentation on real orthophotos: models side by side on the held-out SWISSIMAGE tiles.

    python tools/bench_treeseg_real.py --model synth=models/treeseg-synth.onnx \\
        --model real=models/treeseg-real.onnx --json docs/bench/treeseg_real.json

Each model segments the four hand-labelled tiles ``img/1091-322_{00,05,11,19}.tif`` of
``../shared/data/detectree_swiss`` with ``gsrecon segment`` (the original JPEG-compressed GeoTIFFs, its
defaults: resampled to the model's GSD, threshold 0.5) and is scored against ``response_img/``: Dice, IoU,
precision and recall per tile and over the pooled pixels. These tiles are never used for training, model
selection or the threshold. ``--detectree MASKDIR`` scores masks detectree wrote for the same tiles
(``tools/detectree_anchor.py``, run in its own environment: detectree is GPL and not a dependency).
``--lidar-labels`` also reports how the canopy labels made from the lidar (our rule, classes ignored)
agree with those made from its ASPRS classes, on ``lidar/ref-img.tif``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import tempfile
import time

import numpy as np

DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "detectree_swiss"
TEST_TILES = ("1091-322_00", "1091-322_05", "1091-322_11", "1091-322_19")


def scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    tp, fp, fn = int((pred & gt).sum()), int((pred & ~gt).sum()), int((~pred & gt).sum())
    return {"dice": 2 * tp / max(1, 2 * tp + fp + fn), "iou": tp / max(1, tp + fp + fn),
            "precision": tp / max(1, tp + fp), "recall": tp / max(1, tp + fn), "tp": tp, "fp": fp, "fn": fn}


def pooled(rows: list[dict]) -> dict:
    tp, fp, fn = (sum(r[k] for r in rows) for k in ("tp", "fp", "fn"))
    return {"dice": 2 * tp / max(1, 2 * tp + fp + fn), "iou": tp / max(1, tp + fp + fn),
            "precision": tp / max(1, tp + fp), "recall": tp / max(1, tp + fn),
            "min_tile_dice": min(r["dice"] for r in rows)}


def truth(tile: str, data: pathlib.Path) -> np.ndarray:
    from gsrecon.seg.data import load_mask

    return load_mask(data / "response_img" / f"{tile}.tif").astype(bool)


def score_model(model: str, data: pathlib.Path, work: pathlib.Path) -> dict:
    from gsrecon.core.io.rasters import read_geotiff
    from gsrecon.seg.infer import segment

    rows, secs = [], 0.0
    for tile in TEST_TILES:
        out = work / f"{pathlib.Path(model).stem}_{tile}.tif"
        t = time.perf_counter()
        info = segment(data / "img" / f"{tile}.tif", model, out)
        secs += time.perf_counter() - t
        pred = read_geotiff(out).array > 0
        rows.append({"tile": tile, **scores(pred, truth(tile, data)), "resampled": info["resampled"]})
    return {"model": model, "per_tile": rows, "pooled": pooled(rows), "seconds": round(secs, 2)}


def score_masks(folder: pathlib.Path, data: pathlib.Path) -> dict:
    from gsrecon.seg.data import load_mask

    rows = [{"tile": t, **scores(load_mask(folder / f"{t}.tif").astype(bool), truth(t, data))} for t in TEST_TILES]
    return {"model": str(folder), "per_tile": rows, "pooled": pooled(rows)}


def lidar_agreement(data: pathlib.Path) -> dict:
    from gsrecon.core.io.rasters import geotiff_info
    from gsrecon.geom.canopy import CanopyConfig, canopy_labels

    info = geotiff_info(data / "lidar" / "ref-img.tif")
    cloud = data / "lidar" / "lidar.laz"
    ref = canopy_labels(cloud, info.grid, info.crs, CanopyConfig(classes="use"))
    rule = canopy_labels(cloud, info.grid, info.crs, CanopyConfig(classes="ignore"))
    v = ref.valid & rule.valid
    return {"classes": {k: ref.info[k] for k in ("canopy_share", "valid_share", "spacing_m")},
            "rule": {k: rule.info[k] for k in ("canopy_share", "valid_share", "spacing_m")},
            "rule_vs_classes": scores(rule.mask[v], ref.mask[v])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=[], help="NAME=PATH (.onnx or .pt); repeat")
    ap.add_argument("--detectree", help="folder of detectree's masks for the test tiles (NAME.tif)")
    ap.add_argument("--lidar-labels", action="store_true")
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    data = pathlib.Path(args.data)
    if not (data / "response_img").is_dir():
        print(f"{data}: no response_img/ (the detectree_swiss data)", file=sys.stderr)
        return 2
    out = {"tiles": list(TEST_TILES), "models": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for spec in args.model:
            name, _, path = spec.partition("=")
            out["models"][name] = score_model(path, data, pathlib.Path(tmp))
    if args.detectree:
        out["models"]["detectree"] = score_masks(pathlib.Path(args.detectree), data)
    if args.lidar_labels:
        out["lidar_labels"] = lidar_agreement(data)
    for name, r in out["models"].items():
        p = r["pooled"]
        tiles = "  ".join(f"{t['tile'][-2:]}: {t['dice']:.3f}" for t in r["per_tile"])
        print(f"{name:>10}: pooled Dice {p['dice']:.3f} (P {p['precision']:.3f}, R {p['recall']:.3f})  {tiles}")
    if "lidar_labels" in out:
        print("lidar labels, rule vs classes: Dice", round(out["lidar_labels"]["rule_vs_classes"]["dice"], 3))
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
