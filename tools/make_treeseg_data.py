#!/usr/bin/env python
"""Synthetic orthophotos + tree masks for training the tree-segmentation U-Net.

    python tools/make_treeseg_data.py --seeds 100-107 --out data/treeseg

Each seed is a demo-sized town (3x3 lots, 0.1 m GSD) with more trees and more green roofs than the
default, so lawns and green roofs are plentiful negatives. Seeds used here must never be used to
report validation figures of the shipped model (the model card lists them).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time


def parse_seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += list(range(int(a), int(b) + 1))
        else:
            out.append(int(part))
    return out


def main(argv=None) -> int:
    from gsrecon.synth import preset
    from gsrecon.synth.generate import synthesize_ortho

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="100-107")
    ap.add_argument("--out", default="data/treeseg")
    ap.add_argument("--trees-per-lot", type=float, default=3.0)
    ap.add_argument("--green-roof-fraction", type=float, default=0.6)
    args = ap.parse_args(argv)
    for seed in parse_seeds(args.seeds):
        t = time.perf_counter()
        cfg = preset("demo", seed=seed, trees_per_lot=args.trees_per_lot, green_roof_fraction=args.green_roof_fraction)
        synthesize_ortho(cfg, pathlib.Path(args.out) / f"seed_{seed}")
        print(f"seed {seed}: {time.perf_counter() - t:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
