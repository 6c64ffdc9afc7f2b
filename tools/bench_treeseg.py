#!/usr/bin/env python
"""Benchmark of `gsrecon segment`: ONNX Runtime vs PyTorch eager on CPU, enhanced vs plain U-Net.

    python tools/bench_treeseg.py --onnx models/treeseg-synth.onnx --ckpt models/treeseg-synth.pt \
        --ortho data/treeseg_test/seed_900/ortho/ortho.tif --sizes 1024,2048,4096

The test orthophoto is mirrored up to each size and written as a GeoTIFF; each run is
`gsrecon segment` file to file (streamed in and out) in its own process, so its peak RSS (VmHWM)
is its own. Reports MPix/s (median of --reps) and the rise of peak RSS over the loaded runtime.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def _vmhwm_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024
    return float("nan")


def make_ortho(src: str, n: int, out: str) -> float:
    """The source orthophoto mirrored up to n x n, written as a GeoTIFF; returns its size in MB."""
    import numpy as np

    from gsrecon.core.frames import RasterGrid
    from gsrecon.core.io.rasters import read_raster, write_geotiff

    img_r = read_raster(src)
    img, grid = img_r.array, img_r.grid
    reps_y, reps_x = -(-n // img.shape[0]), -(-n // img.shape[1])
    tiles = [[img if (i + j) % 2 == 0 else img[:, ::-1] for j in range(reps_x)] for i in range(reps_y)]
    big = np.ascontiguousarray(np.concatenate([np.concatenate(row, axis=1) for row in tiles], axis=0)[:n, :n])
    write_geotiff(out, big, RasterGrid(grid.x0, grid.y0, grid.gsd_m, n, n), crs=img_r.crs)
    return big.nbytes / 2**20


def run_one(spec: dict) -> dict:
    """`gsrecon segment` file to file (streamed GeoTIFF in and out), timed; peak RSS rise."""
    from gsrecon.core.io.rasters import geotiff_info
    from gsrecon.seg.infer import _Runner, segment
    from gsrecon.seg.config import SegmentConfig

    _Runner(spec["model"])  # load the runtime libraries before the baseline
    geotiff_info(spec["ortho_big"])  # load GDAL before the baseline
    cfg = SegmentConfig(tile_px=spec["tile"], overlap_px=spec["overlap"])
    base = _vmhwm_mb()
    times = []
    for r in range(spec["reps"] + 1):
        t0 = time.perf_counter()
        info = segment(spec["ortho_big"], spec["model"], spec["ortho_big"] + f".{spec['kind']}.mask.tif", cfg)
        if r:
            times.append(time.perf_counter() - t0)
    t = statistics.median(times)
    n = spec["size"]
    return {**spec, "seconds": t, "mpix_per_s": n * n / t / 1e6, "peak_mb": _vmhwm_mb(), "rss_before_mb": base,
            "tile_px": info["tile_px"], "batch_size": info["batch_size"]}


def latency(spec: dict) -> dict:
    """Per-tile latency and size of the enhanced and plain U-Nets (untrained weights: speed only)."""
    import torch

    from gsrecon.seg.model import UNet, UNetConfig, count_flops, count_parameters

    torch.set_num_threads(spec["threads"])
    rows = []
    for name, cfg in (("enhanced", UNetConfig()), ("plain", UNetConfig.plain())):
        net = UNet(cfg).eval()
        x = torch.rand(1, 3, spec["tile"], spec["tile"])
        with torch.no_grad():
            net(x)
            ts = []
            for _ in range(5):
                t0 = time.perf_counter()
                net(x)
                ts.append(time.perf_counter() - t0)
        rows.append({"model": name, "params": count_parameters(net), "gmac": count_flops(net, spec["tile"], spec["tile"]) / 1e9,
                     "latency_s": statistics.median(ts), "tile": spec["tile"]})
    return {"latency": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--onnx")
    ap.add_argument("--ckpt")
    ap.add_argument("--ortho")
    ap.add_argument("--sizes", default="1024,2048,4096")
    ap.add_argument("--tile", type=int, default=None,
                    help="tile size (model px); default: chosen per image, as gsrecon segment does")
    ap.add_argument("--overlap", type=int, default=32)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("GSRECON_NUM_THREADS", "2")))
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--out")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        spec = json.loads(args.one)
        print(json.dumps(latency(spec) if spec.get("latency") else run_one(spec)))
        return 0
    if not (args.onnx and args.ckpt and args.ortho):
        ap.error("--onnx, --ckpt and --ortho are required")
    env = {**os.environ, "GSRECON_NUM_THREADS": str(args.threads), "OMP_NUM_THREADS": str(args.threads)}
    rows = []
    import tempfile

    tmpdir = tempfile.mkdtemp(prefix="bench_treeseg_")
    for size in map(int, args.sizes.split(",")):
        big = os.path.join(tmpdir, f"ortho_{size}.tif")
        image_mb = make_ortho(args.ortho, size, big)
        for kind, model in (("onnx", args.onnx), ("torch", args.ckpt)):
            spec = {"size": size, "kind": kind, "model": model, "ortho_big": big, "tile": args.tile,
                    "overlap": args.overlap, "reps": args.reps, "image_mb": image_mb}
            p = subprocess.run([sys.executable, __file__, "--one", json.dumps(spec)], capture_output=True, text=True,
                               env=env)
            if p.returncode:
                print(p.stderr[-2000:], file=sys.stderr)
                return 1
            r = json.loads(p.stdout.strip().splitlines()[-1])
            rows.append(r)
            print(f"{kind:5s} {size}x{size} (tiles {r['tile_px']} px x {r['batch_size']}): {r['seconds']:.2f} s, "
                  f"{r['mpix_per_s']:.2f} MPix/s, peak RSS rise "
                  f"{r['peak_mb'] - r['rss_before_mb']:.0f} MB (the image is {r['image_mb']:.0f} MB)", flush=True)
    p = subprocess.run([sys.executable, __file__, "--one", json.dumps({"latency": True, "tile": args.tile or 256,
                                                                       "threads": args.threads})],
                       capture_output=True, text=True, env=env)
    lat = json.loads(p.stdout.strip().splitlines()[-1])["latency"]
    for r in lat:
        print(f"{r['model']:8s}: {r['params']:,} parameters, {r['gmac']:.2f} GMAC per {r['tile']}^2 tile, "
              f"PyTorch latency {r['latency_s'] * 1000:.0f} ms")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"threads": args.threads, "rows": rows, "latency": lat}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
