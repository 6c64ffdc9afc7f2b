"""Train the tree-segmentation U-Net: ``python train/treeseg.py fit --config configs/treeseg.yaml``."""

from gsrecon.geom.canopy import canopy_labels
from gsrecon.seg.train import cli_main

if __name__ == "__main__":
    cli_main(point_labeller=canopy_labels)
