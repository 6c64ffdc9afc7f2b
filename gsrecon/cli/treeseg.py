"""The tree model's commands: ``train-treeseg`` (LightningCLI) and ``export-onnx``."""

from __future__ import annotations

import argparse

from gsrecon.cli.commands import help_of
from gsrecon.cli.common import command
from gsrecon.geom.canopy import canopy_labels
from gsrecon.seg.export import export_onnx, load_checkpoint
from gsrecon.seg.train import cli_main


def cmd_train_treeseg(args) -> int:
    cli_main(args.lightning_args, point_labeller=canopy_labels)
    return 0


def cmd_export_onnx(args) -> int:
    worst = export_onnx(load_checkpoint(args.checkpoint), args.out, opset=args.opset)
    print(f"exported {args.checkpoint} -> {args.out} (ONNX Runtime vs PyTorch float64: max |diff| {worst:.2e})")
    return 0


def register(sub) -> None:
    tt = sub.add_parser("train-treeseg", help=help_of("train-treeseg"), add_help=False)
    tt.add_argument("lightning_args", nargs=argparse.REMAINDER)
    tt.set_defaults(func=cmd_train_treeseg, quiet=False, verbose=False)

    eo = command(sub, "export-onnx", cmd_export_onnx, config=False)
    eo.add_argument("checkpoint")
    eo.add_argument("--out", required=True)
    eo.add_argument("--opset", type=int, default=17)
