"""Images to a georeferenced sparse model (pycolmap), and the block partition of the scene."""

from gsrecon.sfm.colmap import SfmConfig, SfmResult, run_sfm
from gsrecon.sfm.partition import PartitionConfig, PartitionResult, partition

__all__ = ["PartitionConfig", "PartitionResult", "SfmConfig", "SfmResult", "partition", "run_sfm"]
