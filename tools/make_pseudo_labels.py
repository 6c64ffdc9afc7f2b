#!/usr/bin/env python
"""Pseudo-labels for unlabelled orthophotos: a model's confident pixels as labels, the rest unlabelled.

    python tools/make_pseudo_labels.py --model runs/treeseg-real-r1.pt --out data/treeseg-pseudo \\
        --config configs/treeseg-real.yaml --run runs/treeseg-real-r2 \\
        ../shared/data/detectree_swiss/img/*.tif --exclude 1091-322_00,1091-322_05,1091-322_11,1091-322_19

For each orthophoto the model's tree probability p (``gsrecon segment``'s tiling, at the model's GSD) becomes a
label GeoTIFF on the orthophoto's grid: 1 where p >= --high, 0 where p <= --low, nodata (255) between, so
the uncertain pixels stay out of the loss. Writes ``OUT/NAME.tif`` and ``OUT/config.yaml``: the next round's
overrides of ``--config`` (its ``data.pairs`` with the pseudo-labelled ones added as ``train_only``, never
validation; ``model.init_from`` the model given; the run folder ``--run``), used as
``train/treeseg.py fit --config CONFIG --config OUT/config.yaml``. Orthophotos named in --exclude (the test
tiles) are skipped and reported: no pixel of them may be used.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np


def main(argv=None) -> int:
    import yaml

    from gsrecon.core.io.rasters import write_geotiff
    from gsrecon.seg.data import read_ortho
    from gsrecon.seg.infer import _Runner, predict
    from gsrecon.seg.config import SegmentConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("orthos", nargs="+")
    ap.add_argument("--model", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--low", type=float, default=0.2)
    ap.add_argument("--high", type=float, default=0.8)
    ap.add_argument("--exclude", default="", help="comma-separated names (file stems) never to label")
    ap.add_argument("--config", required=True, help="the training config of this round")
    ap.add_argument("--run", required=True, help="run folder of the next round")
    args = ap.parse_args(argv)
    exclude = {e for e in args.exclude.split(",") if e}
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runner = _Runner(args.model)
    pairs, skipped = [], []
    for path in map(pathlib.Path, args.orthos):
        if path.stem in exclude:
            skipped.append(path.stem)
            continue
        o = read_ortho(path)
        if o.grid is None:
            print(f"{path}: not georeferenced, skipped", file=sys.stderr)
            continue
        p = predict(o.image, runner, SegmentConfig(), gsd_m=o.grid.gsd_m)
        label = np.full(p.shape, 255, np.uint8)
        label[p >= args.high] = 1
        label[p <= args.low] = 0
        if o.valid is not None:
            label[~o.valid] = 255
        write_geotiff(out / f"{path.stem}.tif", label, o.grid, crs=o.crs, nodata=255)
        pairs.append({"image": str(path), "label": str(out / f"{path.stem}.tif"), "train_only": True})
        print(f"{path.stem}: tree {np.mean(label == 1):.3f}, not tree {np.mean(label == 0):.3f}, "
              f"unlabelled {np.mean(label == 255):.3f}")
    base = yaml.safe_load(pathlib.Path(args.config).read_text())
    trainer = {"default_root_dir": args.run, "logger": {**base["trainer"]["logger"],
                                                        "init_args": {"save_dir": args.run, "name": "tb"}}}
    nxt = {"trainer": trainer, "model": {"init_from": args.model},
           "data": {"pairs": list(base["data"].get("pairs") or []) + pairs}}
    (out / "config.yaml").write_text(yaml.safe_dump(nxt, sort_keys=False))
    print(f"{len(pairs)} pseudo-labelled, skipped (excluded): {', '.join(sorted(skipped)) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
