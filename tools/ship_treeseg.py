#!/usr/bin/env python
"""Pick the best checkpoint of a tree-segmentation run and ship it as NAME.onnx + NAME.pt.

    python tools/ship_treeseg.py runs/treeseg --out models/treeseg-synth
"""

from __future__ import annotations

import argparse
import pathlib
import sys


def main(argv=None) -> int:
    from gsrecon.seg.export import export_onnx, load_checkpoint, save_weights

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--out", required=True, help="path prefix: writes PREFIX.onnx and PREFIX.pt")
    args = ap.parse_args(argv)
    ckpts = sorted(pathlib.Path(args.run).rglob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if not ckpts:
        print(f"{args.run}: no best-*.ckpt", file=sys.stderr)
        return 2
    best = ckpts[-1]
    model = load_checkpoint(best)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    worst = export_onnx(model, out.with_suffix(".onnx"))
    save_weights(model, out.with_suffix(".pt"), source=str(best))
    print(f"{best} -> {out.with_suffix('.onnx')} (parity {worst:.1e}), {out.with_suffix('.pt')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
