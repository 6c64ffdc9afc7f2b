#!/usr/bin/env python
"""The tree U-Net's exported graph, model alone in ONNX Runtime: the literal up-sampling merge, the merge
before the up-sampling (`up_and_reduce`), that with the LayerNorm centring folded (`fold_centring`), and
that with the LayerNorm scales folded too (`fold_scale`, what `export_onnx` writes), alternated. With ``--static``, the exported graph in a session for every
shape against one whose free dimensions are fixed to the batch's shape (what `gsrecon segment` runs).

    python tools/bench_treeseg_graph.py --ckpt models/treeseg-synth.pt --batch 8 --tile 256 --reps 8 \
        --json docs/bench/treeseg_graph.json
    python tools/bench_treeseg_graph.py --ckpt models/treeseg-synth.pt --batch 2 --tile 448 --reps 8 \
        --static --json docs/bench/treeseg_static_shapes.json
    python tools/bench_treeseg_graph.py --ckpt models/treeseg-synth.pt --batch 2 --tile 448 --reps 6 --profile

``--profile``: where ONNX Runtime spends the exported graph's time (its profiler, the dimensions fixed),
per operator type.

Each variant of the same weights is exported (opset 17, as `export_onnx`) and run on the same random
batch; MPix/s of tile pixels per run, their medians, and each variant's max |difference| from the
first.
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
    import numpy as np
    import onnxruntime as ort
    import torch

    from gsrecon.core.runtime import num_threads
    from gsrecon.seg.export import load_checkpoint
    from gsrecon.seg.model import fold_centring, fold_scale, up_and_reduce_reference

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--static", action="store_true",
                    help="the exported graph with free dimensions against fixed ones")
    ap.add_argument("--profile", action="store_true", help="the exported graph's time per operator type")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    net = load_checkpoint(args.ckpt)

    class Literal(torch.nn.Module):
        def __init__(self, unet):
            super().__init__()
            self.unet = unet

        def forward(self, x):
            return self.unet.forward_with(x, up_and_reduce_reference)

    if args.profile:
        return profile(fold_scale(fold_centring(net)), args)
    variants = {"literal merge": Literal(net), "merge": net, "merge + folded centring": fold_centring(net),
                "merge + folded centring and scale": fold_scale(fold_centring(net))}
    if args.static:
        variants = {"free dimensions": fold_scale(fold_centring(net)), "dimensions fixed": fold_scale(fold_centring(net))}
    x = np.random.default_rng(0).random((args.batch, 3, args.tile, args.tile), dtype=np.float32)
    sessions, outputs = {}, {}
    for name, model in variants.items():
        sessions[name] = session(model, x, fixed=name == "dimensions fixed")
        outputs[name] = sessions[name].run(None, {"image": x})[0]
    first = next(iter(outputs.values()))
    runs = {k: [] for k in sessions}
    for _ in range(args.reps):
        for name, sess in sessions.items():
            t0 = time.perf_counter()
            sess.run(None, {"image": x})
            runs[name].append(x.shape[0] * args.tile ** 2 / (time.perf_counter() - t0) / 1e6)
    rows = {k: {"mpix_per_s": v, "median": statistics.median(v),
                "max_abs_diff_vs_first": float(np.abs(outputs[k] - first).max())} for k, v in runs.items()}
    for k, r in rows.items():
        print(f"{k:24s} {r['median']:.2f} MPix/s (runs {', '.join(f'{v:.2f}' for v in r['mpix_per_s'])}); "
              f"max |diff| {r['max_abs_diff_vs_first']:.1e}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": num_threads(), "ckpt": args.ckpt, "batch": args.batch, "tile": args.tile,
                       "onnxruntime": ort.__version__,
                       "variants": rows}, f, indent=1)
    return 0


def session(model, x, *, fixed: bool, profile_prefix: str | None = None):
    """``model`` exported as `export_onnx` does (opset 17, free batch, height and width) in an ONNX Runtime
    session; ``fixed``: its free dimensions fixed to the shape of ``x``."""
    import onnxruntime as ort
    import torch

    from gsrecon.core.runtime import num_threads

    path = os.path.join(tempfile.mkdtemp(prefix="bench_graph_"), "model.onnx")
    torch.onnx.export(model.eval(), (torch.from_numpy(x[:1]),), path, dynamo=False, opset_version=17,
                      input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                    "logits": {0: "batch", 2: "height", 3: "width"}})
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = num_threads()
    opts.inter_op_num_threads = 1
    if fixed:
        for dim, size in zip(("batch", "height", "width"), (x.shape[0], x.shape[2], x.shape[3])):
            opts.add_free_dimension_override_by_name(dim, size)
    if profile_prefix:
        opts.enable_profiling = True
        opts.profile_file_prefix = profile_prefix
    return ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])


def profile(model, args) -> int:
    """Print the share of each ONNX operator type (and the layout reorders ONNX Runtime inserts) in
    ``args.reps`` runs of a batch, ONNX Runtime's profiler on, the dimensions fixed to the batch."""
    import collections

    import numpy as np

    from gsrecon.core.runtime import num_threads

    x = np.random.default_rng(0).random((args.batch, 3, args.tile, args.tile), dtype=np.float32)
    sess = session(model, x, fixed=True, profile_prefix=os.path.join(tempfile.mkdtemp(prefix="bench_graph_"), "profile"))
    for _ in range(args.reps + 1):
        sess.run(None, {"image": x})
    with open(sess.end_profiling()) as f:
        events = json.load(f)
    time_us, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            time_us[e["args"]["op_name"]] += e["dur"]
            count[e["args"]["op_name"]] += 1
    total = sum(time_us.values())
    runs = args.reps + 1
    print(f"{args.batch} x {args.tile}², {num_threads()} threads: {total / runs / 1000:.1f} ms of kernels per run")
    for op, t in time_us.most_common():
        print(f"  {op:16s} {100 * t / total:5.1f} %  ({count[op] // runs} per run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
