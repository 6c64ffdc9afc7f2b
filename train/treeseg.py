"""Train the tree-segmentation U-Net: ``python train/treeseg.py fit --config configs/treeseg.yaml``
(the same as ``gsrecon train-treeseg fit --config ...``: bad data is a one-line error, not a traceback)."""

import sys

from gsrecon.cli import main

if __name__ == "__main__":
    sys.exit(main(["train-treeseg", *sys.argv[1:]]))
