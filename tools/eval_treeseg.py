#!/usr/bin/env python
"""Evaluate a tree-segmentation model on synthetic towns never used in training.

    python tools/eval_treeseg.py --model models/treeseg-synth.onnx --seeds 900-903

For each seed the town is rebuilt (same generator and options as tools/make_treeseg_data.py), its
orthophoto segmented with `gsrecon segment`'s code, and the mask scored against the ground truth:
Dice, IoU, accuracy — and the share of green-roof and lawn pixels wrongly called tree, the
negatives colour alone cannot separate.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def main(argv=None) -> int:
    from gsrecon.core.frames import RasterGrid
    from gsrecon.eval.masks import mask_metrics
    from gsrecon.seg.infer import _Runner, predict
    from gsrecon.seg.config import SegmentConfig
    from gsrecon.synth import preset
    from gsrecon.synth.render import Renderer
    from gsrecon.synth.scene import CROWN, ROOF, TERRAIN, TRUNK, build_scene

    sys.path.insert(0, "tools")
    from make_treeseg_data import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--seeds", default="900-903")
    ap.add_argument("--trees-per-lot", type=float, default=3.0)
    ap.add_argument("--green-roof-fraction", type=float, default=0.6)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    runner = _Runner(args.model)
    rows = []
    tp = fp = fn = tn = 0
    green_fp = green_n = lawn_fp = lawn_n = 0
    for seed in parse_seeds(args.seeds):
        cfg = preset("demo", seed=seed, trees_per_lot=args.trees_per_lot, green_roof_fraction=args.green_roof_fraction)
        sc = build_scene(cfg)
        r = Renderer(sc)
        xmin, ymin, xmax, ymax = sc.bounds
        grid = RasterGrid.covering(xmin, ymin, xmax, ymax, cfg.ortho_gsd_m)
        ortho, _, sem = r.render_ortho(grid, float(sc.vertices[:, 2].max()) + 10)
        # which roof pixels are green roofs: cast again to get the triangle's building
        X, Y = grid.centres()
        o = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, float(sc.vertices[:, 2].max()) + 10)])
        h = r.cast(o, np.tile([0.0, 0, -1], (len(o), 1)))
        obj = np.where(h.valid, sc.tri_object[np.maximum(h.tri, 0)], -1).reshape(sem.shape)
        green_b = np.array([b.spec.roof_material == "green" for b in sc.buildings])
        green = (sem == ROOF) & (obj >= 0) & green_b[np.clip(obj, 0, len(green_b) - 1)]
        gt = np.isin(sem, [CROWN, TRUNK])
        pred = predict(ortho, runner, SegmentConfig(), gsd_m=cfg.ortho_gsd_m) >= 0.5   # at the model's GSD
        m = mask_metrics(pred, gt)
        lawn = sem == TERRAIN
        m.update({"seed": seed, "green_roof_px": int(green.sum()),
                  "green_roof_false_tree": float(pred[green].mean()) if green.any() else None,
                  "terrain_false_tree": float(pred[lawn].mean())})
        rows.append(m)
        tp += (pred & gt).sum(); fp += (pred & ~gt).sum(); fn += (~pred & gt).sum(); tn += (~pred & ~gt).sum()
        green_fp += pred[green].sum(); green_n += green.sum(); lawn_fp += pred[lawn].sum(); lawn_n += lawn.sum()
        g = m["green_roof_false_tree"]
        print(f"seed {seed}: Dice {m['dice']:.4f}  IoU {m['iou']:.4f}  accuracy {m['accuracy']:.4f}  "
              f"green roofs called tree {'n/a' if g is None else f'{g:.4f}'}  "
              f"terrain called tree {m['terrain_false_tree']:.4f}")
    pooled = {"dice": 2 * tp / (2 * tp + fp + fn), "iou": tp / (tp + fp + fn), "accuracy": (tp + tn) / (tp + fp + fn + tn),
              "green_roof_false_tree": float(green_fp / max(green_n, 1)), "terrain_false_tree": float(lawn_fp / lawn_n)}
    pooled = {k: float(v) for k, v in pooled.items()}
    print("pooled:", json.dumps({k: round(v, 4) for k, v in pooled.items()}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"model": args.model, "seeds": args.seeds, "per_seed": rows, "pooled": pooled}, f, indent=1,
                      default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
