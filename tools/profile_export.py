#!/usr/bin/env python
"""Where the dense export spends its time: cProfile over the depth export of a few views of one block.

    python tools/profile_export.py runs/demo/fit --block 0 --views 8 [--top 15]

Prints the seconds per view and the functions of largest cumulative time (the export's own steps:
rendering, propagation, its matching costs).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit_dir", help="a fit's output folder (fit.json and its blocks)")
    ap.add_argument("--block", type=int, default=0, help="index of the block in fit.json")
    ap.add_argument("--views", type=int, default=8, help="how many of the block's views to export")
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args(argv)

    from gsrecon.core.runtime import configure_threads
    from gsrecon.splat.config import ExportConfig
    from gsrecon.splat.export import block_views, depth_points, load_block_gaussians, read_fit

    configure_threads()
    cfg = ExportConfig()
    fit = read_fit(args.fit_dir)
    block = fit["blocks"][args.block]
    g, _ = load_block_gaussians(fit, block, crop=False)
    views = block_views(fit, block, cfg.downscale)[:args.views]
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    depth_points(g, views, cfg)
    prof.disable()
    seconds = time.perf_counter() - t
    print(f"{block['block_id']}: {len(views)} views in {seconds:.1f} s ({seconds / len(views):.2f} s per view, "
          "under cProfile)")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
