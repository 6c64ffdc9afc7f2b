#!/usr/bin/env python
"""Benchmark of gsrecon.splat.rasterize against the dense reference.

For N Gaussians and image sizes it reports forward and forward+backward medians, peak memory,
and throughput (pixel-Gaussian pairs evaluated per second). Each configuration runs in its own
subprocess so peak memory (RSS on CPU, max allocated on CUDA) belongs to that run alone.

The dense reference evaluates every Gaussian at every pixel; where that would exceed
``--dense-budget`` (pixels x Gaussians), it is timed on a horizontal strip of the image (same
camera, fewer rows) and scaled by rows: its cost is exactly linear in the pixel count.

    python tools/bench_rasterizer.py --out docs/bench_rasterizer.json          # CPU, all sizes
    python tools/bench_rasterizer.py --counts 100000 --sizes 256x256 --tile-sizes 16,8,4
    python tools/bench_rasterizer.py --garden ../shared/data/gsplat_garden/test_garden.npz
    python tools/bench_rasterizer.py --profile --counts 100000 --sizes 256x256 --tile-sizes auto
    python tools/bench_rasterizer.py --threads 1 --tile-sizes auto --batch-elems 2^21,auto --no-dense
    python tools/bench_rasterizer.py --threads 1 --fitted runs/demo:block_1_0 --batch-elems 2^21,2^19,2^18,2^17 --reps 5
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import statistics
import subprocess
import sys
import time


def make_scene(n: int, width: int, height: int, seed: int, device: str):
    """N Gaussians in the view frustum, 4-8 m away, projected std 0.3-3 px (log-uniform)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    f = 0.9 * width
    z = torch.rand(n, generator=g) * 4 + 4
    u = torch.rand(n, generator=g) * width * 1.1 - 0.05 * width
    v = torch.rand(n, generator=g) * height * 1.1 - 0.05 * height
    means = torch.stack([(u - width / 2) * z / f, (v - height / 2) * z / f, z], 1)
    px = torch.exp(torch.rand(n, 3, generator=g) * (torch.log(torch.tensor(3.0)) - torch.log(torch.tensor(0.3)))
                   + torch.log(torch.tensor(0.3)))
    scales = px * z[:, None] / f
    quats = torch.randn(n, 4, generator=g)
    opac = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n, 3, generator=g)
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return [t.to(device) for t in (means, quats, scales, opac, colors)], torch.eye(4, device=device), K.to(device)


def peak_memory_mb(device: str) -> float:
    """Peak memory so far: CUDA max allocated, or the process's peak RSS (VmHWM)."""
    if device == "cuda":
        import torch

        return torch.cuda.max_memory_allocated() / 2**20
    return _status_kb("VmHWM") / 1024


def current_memory_mb(device: str) -> float:
    if device == "cuda":
        import torch

        return torch.cuda.memory_allocated() / 2**20
    return _status_kb("VmRSS") / 1024


def _status_kb(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return float(line.split()[1])
    return float("nan")


def reset_peak() -> None:
    """Reset VmHWM to the current RSS (Linux: write 5 to clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def tile_sizes(text: str) -> list:
    """``--tile-sizes``: integers, or ``auto`` (the rasterizer's default: chosen per render)."""
    return [None if s.strip() == "auto" else int(s) for s in text.split(",")]


def batch_elems(text: str) -> list:
    """``--batch-elems``: integers (or powers as ``2^18``), or ``auto`` (the rasterizer's default)."""
    out = []
    for s in text.split(","):
        s = s.strip()
        out.append(None if s == "auto" else 2 ** int(s[2:]) if s.startswith("2^") else int(s))
    return out


def chosen_tile_size(params, vm, K, W, H) -> int:
    """The tile size ``rasterize(tile_size=None)`` picks for this scene."""
    from gsrecon.splat.projection import project_gaussians
    from gsrecon.splat.tiling import choose_tile_size

    means, quats, scales, opac, _ = params
    p = project_gaussians(means, quats / quats.norm(dim=-1, keepdim=True), scales, vm, K, "pinhole", 0.01, 1e10, 0.3)
    return choose_tile_size(p.means2d, p.cov2d, opac, p.valid, W, H)


def run_one(spec: dict) -> dict:
    """Time one configuration (called in a subprocess)."""
    import torch

    from gsrecon.splat import rasterize, rasterize_dense

    torch.set_num_threads(spec["threads"])
    dev = spec["device"]
    n, W, H = spec["n"], spec["width"], spec["height"]
    params, vm, K = make_scene(n, W, H, 0, dev)
    rows = H
    if spec["impl"] == "dense":
        rows = min(H, spec["dense_budget"] // max(1, n * W))
        if rows < 1:
            return {**spec, "skipped": f"one row of {W} px x {n} Gaussians exceeds the dense budget"}
        K = K.clone()
        K[1, 2] -= (H - rows) / 2  # the middle strip of the image
    fn = rasterize if spec["impl"] == "fast" else rasterize_dense
    kw = {"tile_size": spec["tile_size"], "max_batch_elems": spec.get("batch_elems")} if spec["impl"] == "fast" else {}
    sync = torch.cuda.synchronize if dev == "cuda" else (lambda: None)
    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    reset_peak()
    base = current_memory_mb(dev)  # scene tensors and libraries: not the rasterizer's
    fwd, full, pairs = [], [], 0
    for rep in range(spec["reps"] + 1):
        p = [t.clone().requires_grad_(True) for t in params]
        sync()
        t0 = time.perf_counter()
        r = fn(*p, vm, K, W, rows, **kw)
        sync()
        t1 = time.perf_counter()
        (r.color.sum() + r.depth.sum() + r.alpha.sum()).backward()
        sync()
        t2 = time.perf_counter()
        pairs = r.n_pairs
        if rep:  # the first run warms up
            fwd.append(t1 - t0)
            full.append(t2 - t0)
    scale = H / rows
    if spec["impl"] == "fast" and spec["tile_size"] is None:
        spec = {**spec, "chosen_tile_size": chosen_tile_size(params, vm, K, W, rows)}
    return {**spec, "rows_timed": rows, "fwd_s": statistics.median(fwd) * scale,
            "fwd_bwd_s": statistics.median(full) * scale, "pairs": pairs * scale,
            "peak_mb": peak_memory_mb(dev) - base,
            "extrapolated": rows < H}


def profile_one(n: int, W: int, H: int, tile_size, threads: int) -> dict:
    """Shares of one forward + backward (after a warm-up): the rasterizer's named steps, by torch.profiler."""
    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    from gsrecon.splat import rasterize

    torch.set_num_threads(threads)
    params, vm, K = make_scene(n, W, H, 0, "cpu")

    def once():
        p = [t.clone().requires_grad_(True) for t in params]
        r = rasterize(*p, vm, K, W, H, tile_size=tile_size)
        (r.color.sum() + r.depth.sum() + r.alpha.sum()).backward()

    once()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        with record_function("total"):
            once()
    times = {e.key: e.cpu_time_total for e in prof.key_averages()}
    total = times["total"]
    names = {"gsrecon.project": "projection (forward)", "gsrecon.bin_tiles": "tile choice + binning",
             "_Composite": "compositing, forward", "_CompositeBackward": "compositing, backward"}
    shares = {label: times.get(key, 0.0) / total for key, label in names.items()}
    shares["the rest (projection backward, autograd)"] = 1.0 - sum(shares.values())
    return shares


def fitted_block(run: str, block: str, threads: int, batches: list, reps: int, n_views: int = 12) -> list[dict]:
    """A run's fitted block (``RUN/fit/BLOCK/gaussians.ply``) rendered from its first ``n_views`` views as the
    fit sees them (its down-sampling, SH degree 3), forward + backward per view at each batch bound, the
    bounds alternated round by round so that the machine's drift falls on all; medians over the rounds."""
    import numpy as np
    import torch

    from gsrecon.splat import rasterize
    from gsrecon.splat.gaussians import Gaussians
    from gsrecon.splat.views import load_views

    torch.set_num_threads(threads)
    fit = json.loads(pathlib.Path(run, "fit", "fit.json").read_text())
    info = next(b for b in fit["blocks"] if b["block_id"] == block)
    origin = np.asarray(info["origin"])
    part = json.loads(pathlib.Path(run, "partition", "blocks.json").read_text())
    names = sorted(next(b for b in part["blocks"] if b["id"] == block)["images"])[:n_views]
    views = load_views(fit["sfm"], names, images_dir=pathlib.Path(run, "synth", "images"),
                       downscale=fit["config"]["downscale"], origin=origin)
    g = Gaussians.from_ply(pathlib.Path(run, "fit", block, "gaussians.ply"), origin=origin)
    times = {be: [] for be in batches}
    for rep in range(reps + 1):
        for be in batches:
            t0 = time.perf_counter()
            for v in views:
                p = [t.detach().clone().requires_grad_(True) for t in (g.means, g.quats, g.scales, g.opacities)]
                r = rasterize(*p, g.colors(v, 3).detach(), v.viewmat, v.K, v.width, v.height, max_batch_elems=be)
                (r.color.square().sum() + r.alpha.sum()).backward()
            if rep:  # the first round warms up
                times[be].append((time.perf_counter() - t0) / len(views))
    return [{"run": run, "block": block, "views": len(views), "width": views[0].width, "height": views[0].height,
             "n": len(g), "threads": threads, "batch_elems": be, "fwd_bwd_s": statistics.median(t)}
            for be, t in times.items()]


def garden(path: str, threads: int, device: str, tile_size: int, reps: int) -> list[dict]:
    """The real 138k-point garden SfM cloud (gsplat's test scene) with 3DGS-style initial scales."""
    import numpy as np
    import torch
    from scipy.spatial import cKDTree

    from gsrecon.splat import rasterize

    torch.set_num_threads(threads)
    d = np.load(path)
    pts = d["means3d"].astype(np.float32)
    dist, _ = cKDTree(pts).query(pts, k=4)
    s = np.sqrt((dist[:, 1:] ** 2).mean(1)).clip(1e-4)
    means = torch.from_numpy(pts).to(device)
    scales = torch.from_numpy(np.repeat(s[:, None], 3, 1).astype(np.float32)).to(device)
    quats = torch.tensor([[1.0, 0, 0, 0]], device=device).repeat(len(pts), 1)
    opac = torch.full((len(pts),), 0.5, device=device)
    colors = torch.from_numpy(d["colors"].astype(np.float32) / 255).to(device)
    W, H = int(d["width"]), int(d["height"])
    rows = []
    for cam in range(len(d["viewmats"])):
        vm = torch.from_numpy(d["viewmats"][cam]).to(device)
        K = torch.from_numpy(d["Ks"][cam]).to(device)
        fwd, full = [], []
        for rep in range(reps + 1):
            p = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
            t0 = time.perf_counter()
            r = rasterize(*p, vm, K, W, H, tile_size=tile_size)
            t1 = time.perf_counter()
            r.color.sum().backward()
            t2 = time.perf_counter()
            if rep:
                fwd.append(t1 - t0)
                full.append(t2 - t0)
        rows.append({"camera": cam, "n": len(pts), "width": W, "height": H, "tile_size": tile_size,
                     "fwd_s": statistics.median(fwd), "fwd_bwd_s": statistics.median(full), "pairs": r.n_pairs,
                     "mean_alpha": float(r.alpha.detach().mean())})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="1000,10000,100000,500000")
    ap.add_argument("--sizes", default="128x128,256x256,512x512,1024x768")
    ap.add_argument("--tile-sizes", default="16")
    ap.add_argument("--batch-elems", default="auto",
                    help="comma-separated bounds on a batch's slots (max_batch_elems); auto = the default")
    ap.add_argument("--threads", type=int, default=int(os.environ.get("GSRECON_NUM_THREADS", "2")))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--dense-budget", type=int, default=30_000_000, help="pixels x Gaussians per dense run")
    ap.add_argument("--dense-reps", type=int, default=1)
    ap.add_argument("--no-dense", action="store_true")
    ap.add_argument("--garden", help="path to gsplat's test_garden.npz")
    ap.add_argument("--fitted", help="RUN:BLOCK, a run's fitted block rendered from its views (e.g. runs/demo:block_1_0)")
    ap.add_argument("--out", help="write the rows as JSON here")
    ap.add_argument("--profile", action="store_true",
                    help="where one forward + backward spends its time (the first count and size, the first tile size)")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(json.loads(args.one))))
        return 0
    if args.profile:
        W, H = map(int, args.sizes.split(",")[0].split("x"))
        shares = profile_one(int(args.counts.split(",")[0]), W, H, tile_sizes(args.tile_sizes)[0], args.threads)
        for name, share in shares.items():
            print(f"{name:28s} {100 * share:5.1f} %")
        return 0
    rows = []
    if args.fitted:
        run, block = args.fitted.rsplit(":", 1)
        rows = fitted_block(run, block, args.threads, batch_elems(args.batch_elems), args.reps)
        for r in rows:
            be = "auto" if r["batch_elems"] is None else f"2^{r['batch_elems'].bit_length() - 1}"
            print(f"{block} {r['views']} views {r['width']}x{r['height']} N={r['n']} batch {be}: "
                  f"fwd+bwd {1000 * r['fwd_bwd_s']:.1f} ms per view")
    elif args.garden:
        for ts in tile_sizes(args.tile_sizes):
            rows += garden(args.garden, args.threads, args.device, ts, args.reps)
        for r in rows:
            print(f"garden cam {r['camera']} {r['width']}x{r['height']} N={r['n']} tile {r['tile_size']}: "
                  f"fwd {r['fwd_s']:.3f} s, fwd+bwd {r['fwd_bwd_s']:.3f} s, "
                  f"{r['pairs'] / r['fwd_bwd_s'] / 1e6:.1f} M pairs/s")
    else:
        for size in args.sizes.split(","):
            W, H = map(int, size.split("x"))
            for n in map(int, args.counts.split(",")):
                impls = [("fast", ts, be) for ts in tile_sizes(args.tile_sizes) for be in batch_elems(args.batch_elems)]
                if not args.no_dense:
                    impls.append(("dense", 0, None))
                for impl, ts, be in impls:
                    spec = {"impl": impl, "tile_size": ts, "n": n, "width": W, "height": H, "threads": args.threads,
                            "device": args.device, "reps": args.reps if impl == "fast" else args.dense_reps,
                            "dense_budget": args.dense_budget, "batch_elems": be}
                    env = {**os.environ, "GSRECON_NUM_THREADS": str(args.threads),
                           "OMP_NUM_THREADS": str(args.threads)}
                    p = subprocess.run([sys.executable, __file__, "--one", json.dumps(spec)], capture_output=True,
                                       text=True, env=env)
                    if p.returncode != 0:
                        print(f"{impl} N={n} {size}: failed: {p.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                        continue
                    r = json.loads(p.stdout.strip().splitlines()[-1])
                    rows.append(r)
                    if "skipped" in r:
                        print(f"{impl:5s} N={n:7d} {size:9s} skipped: {r['skipped']}", flush=True)
                        continue
                    label = f"auto({r['chosen_tile_size']})" if ts is None and impl == "fast" else f"{ts:2d}"
                    label += "" if be is None else f" batch 2^{be.bit_length() - 1}"
                    print(f"{impl:5s} ts={label} N={n:7d} {size:9s} fwd {r['fwd_s']:8.3f} s  fwd+bwd "
                          f"{r['fwd_bwd_s']:8.3f} s  peak {r['peak_mb']:7.0f} MB  "
                          f"{r['pairs'] / r['fwd_bwd_s'] / 1e6:7.1f} M pairs/s"
                          + ("  (dense timed on %d rows, scaled)" % r["rows_timed"] if r["extrapolated"] else ""),
                          flush=True)
    if args.out:
        meta = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                "threads": args.threads, "device": args.device, "python": platform.python_version()}
        import torch

        meta["torch"] = torch.__version__
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
