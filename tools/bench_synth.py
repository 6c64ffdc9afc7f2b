"""The synthetic town's photographs: seconds per photograph rendered in this process and in worker
processes (what ``gsrecon synth`` does with ``GSRECON_NUM_THREADS`` threads), alternated, medians.

    python tools/bench_synth.py [--preset demo] [--photos 16] [--workers 2] [--repeat 2] [--json J]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import shutil
import statistics
import tempfile
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="demo")
    p.add_argument("--photos", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--json")
    args = p.parse_args(argv)
    from gsrecon.core.parallel import ParallelConfig, map_ordered
    from gsrecon.synth import generate, preset, render, scene, sensors

    cfg = preset(args.preset)
    sc = scene.build_scene(cfg)
    town = dict(cfg=cfg, renderer=render.Renderer(sc), poses=sensors.flight_plan(sc), K=sensors.camera_matrix(sc))
    n = min(args.photos, len(town["poses"]))
    seconds: dict[int, list[float]] = {1: [], args.workers: []}
    work = pathlib.Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        for _ in range(args.repeat):
            for workers in seconds:
                shutil.rmtree(work / "photos", ignore_errors=True)
                generate._TOWN.update(town)
                t = time.perf_counter()
                map_ordered(generate._photo, [(cfg, i, str(work / "photos" / f"{i}.jpg")) for i in range(n)],
                            ParallelConfig(workers=workers, chunk=1))
                seconds[workers].append((time.perf_counter() - t) / n)
    finally:
        generate._TOWN.clear()
        shutil.rmtree(work, ignore_errors=True)
    rows = {f"{w} process(es)": round(statistics.median(v), 3) for w, v in seconds.items()}
    for k, v in rows.items():
        print(f"{k:14s} {v:.2f} s per photograph")
    out = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "preset": args.preset,
           "photos": n, "repeat": args.repeat, "seconds_per_photo_median": rows,
           "size_px": [cfg.image_width_px, cfg.image_height_px], "supersample": cfg.supersample}
    if args.json:
        from gsrecon.core.io.atomic import write_json

        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
