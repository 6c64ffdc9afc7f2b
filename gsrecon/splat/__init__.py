"""Gaussian splatting in pure PyTorch: projection, tiled rasterizer, dense reference, SH.

Conventions: OpenCV cameras (+x right, +y down, +z forward), ``viewmat`` world->camera,
quaternions (w, x, y, z), linear scales, pixel (u, v) centred at (u + 0.5, v + 0.5).
"""

from gsrecon.splat.rasterizer import bin_tiles, rasterize
from gsrecon.splat.reference import rasterize_dense
from gsrecon.splat.result import RasterResult
from gsrecon.splat.sh import eval_sh, num_sh_bases

__all__ = ["RasterResult", "bin_tiles", "eval_sh", "num_sh_bases", "rasterize", "rasterize_dense"]
