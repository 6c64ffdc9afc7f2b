#!/usr/bin/env python
"""The detectree anchor for tools/bench_treeseg_real.py: detectree trained on the labels it may see.

Run it in an environment of its own (detectree is GPL-3.0 and never a dependency of gsrecon):

    python3 -m venv /tmp/dtenv && /tmp/dtenv/bin/pip install detectree
    /tmp/dtenv/bin/python tools/detectree_anchor.py --out runs/detectree

Labels: detectree's own ``LidarToCanopy`` on ``lidar/lidar.laz`` (vegetation classes 3-5, its
``tree_threshold`` from its rule of thumb: points per m² times the pixel area), on ``lidar/ref-img.tif``.
Training: ``ClassifierTrainer`` on that one image and mask (its defaults: LightGBM on its pixel features).
Prediction: ``Classifier.predict_img`` (its defaults, max-flow refinement) on the four held-out test tiles,
written as ``OUT/NAME.tif``. The test tiles are never seen in training.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

DATA = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "detectree_swiss"
TEST_TILES = ("1091-322_00", "1091-322_05", "1091-322_11", "1091-322_19")


def main(argv=None) -> int:
    import detectree as dtr
    import laspy
    import numpy as np
    import rasterio

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    data, out = pathlib.Path(args.data), pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ref, cloud = data / "lidar" / "ref-img.tif", data / "lidar" / "lidar.laz"
    las = laspy.read(str(cloud))
    veg = np.isin(np.asarray(las.classification), [3, 4, 5])
    with rasterio.open(ref) as ds:
        pixel_m2 = abs(ds.transform.a * ds.transform.e)
        xmin, ymin, xmax, ymax = ds.bounds
    inside = (las.x >= xmin) & (las.x <= xmax) & (las.y >= ymin) & (las.y <= ymax)
    # density over the ground the cloud covers (cells of 1 m with a point), not the lake it does not
    cells = np.unique(np.stack([np.floor(las.x[inside]), np.floor(las.y[inside])]), axis=1).shape[1]
    density = inside.sum() / max(cells, 1)
    threshold = max(1, int(round(density * pixel_m2 * veg[inside].mean())))
    canopy = out / "ref-canopy.tif"
    dtr.LidarToCanopy(tree_threshold=threshold, output_tree_val=1).to_canopy_mask(
        str(cloud), [3, 4, 5], str(ref), output_filepath=str(canopy))
    clf = dtr.ClassifierTrainer().train_classifier(img_filepaths=[str(ref)], response_img_filepaths=[str(canopy)])
    c = dtr.Classifier(clf=clf)
    for tile in TEST_TILES:
        c.predict_img(str(data / "img" / f"{tile}.tif"), output_filepath=str(out / f"{tile}.tif"))
    from importlib.metadata import version

    print(f"detectree {version('detectree')}: tree_threshold {threshold} (density {density:.1f} pts/m²); masks in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
