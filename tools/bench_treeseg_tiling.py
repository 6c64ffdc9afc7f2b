#!/usr/bin/env python
"""`gsrecon segment` at the chosen tiling against a fixed one, alternated in one process.

    python tools/bench_treeseg_tiling.py --model models/treeseg-synth.onnx \
        --ortho data/treeseg/seed_100/ortho/ortho.tif --sizes 1024,2048,4096 --fixed 256:8 \
        --json docs/bench/treeseg_tiling_ab.json
    python tools/bench_treeseg_tiling.py --model models/treeseg-synth.onnx \
        --ortho data/treeseg/seed_100/ortho/ortho.tif --sizes 1024,2048,4096 --sessions \
        --json docs/bench/treeseg_sessions_ab.json

The orthophoto is mirrored up to each size (as in tools/bench_treeseg.py); after a warm-up run, the
fixed tiling (TILE:BATCH) and the default (chosen per image, `gsrecon.seg.infer.choose_tiling`) run in
turn, GeoTIFF to GeoTIFF; MPix/s of each run and their medians. With ``--sessions``, both at the chosen
tiling: ONNX Runtime's one session for all shapes (free dimensions) against the default, one session per
input shape with the dimensions fixed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time


def main(argv=None) -> int:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_treeseg import make_ortho

    from gsrecon.seg.config import SegmentConfig
    from gsrecon.seg.infer import _Runner, segment

    per_shape = _Runner._session_for

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--ortho", required=True)
    ap.add_argument("--sizes", default="1024,2048,4096")
    ap.add_argument("--fixed", default="256:8", help="TILE:BATCH of the fixed tiling")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--sessions", action="store_true",
                    help="compare one session with free dimensions against sessions per shape")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    tile, batch = map(int, args.fixed.split(":"))
    configs = {f"fixed {tile}/{batch}": SegmentConfig(tile_px=tile, batch_size=batch), "chosen": SegmentConfig()}
    if args.sessions:
        configs = {"one session, free dimensions": SegmentConfig(), "a session per shape": SegmentConfig()}
    tmp = tempfile.mkdtemp(prefix="bench_tiling_")
    rows = []
    for n in map(int, args.sizes.split(",")):
        big = os.path.join(tmp, f"ortho_{n}.tif")
        make_ortho(args.ortho, n, big)
        out = os.path.join(tmp, "mask.tif")
        info = segment(big, args.model, out, SegmentConfig())        # warm-up; the chosen tiling
        runs = {k: [] for k in configs}
        for _ in range(args.reps):
            for k, cfg in configs.items():
                free = k.startswith("one session")
                _Runner._session_for = (lambda self, shape: self.sess) if free else per_shape
                t0 = time.perf_counter()
                segment(big, args.model, out, cfg)
                runs[k].append(n * n / (time.perf_counter() - t0) / 1e6)
        row = {"size": n, "chosen_tile_px": info["tile_px"], "chosen_batch": info["batch_size"],
               "mpix_per_s": runs, "median": {k: statistics.median(v) for k, v in runs.items()}}
        rows.append(row)
        print(f"{n}x{n}: chosen {info['tile_px']} px x {info['batch_size']}; "
              + "; ".join(f"{k} {statistics.median(v):.2f} MPix/s ({', '.join(f'{x:.2f}' for x in v)})"
                          for k, v in runs.items()), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": os.environ.get("GSRECON_NUM_THREADS"), "model": args.model,
                       "compared": list(configs), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
